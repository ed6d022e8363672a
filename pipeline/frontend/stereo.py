"""Stereo matching of corners along rectified epipolar lines.

The rig is rectified from camera.json with ``cv2.stereoRectify`` (so a slightly misaligned
rig still works); corner pixels are mapped into the rectified pair with
``cv2.undistortPoints``, where a match has |v_l - v_r| small and a disparity
d = u_l - u_r inside [f B / Z_max, f B / Z_min] for the expected range [Z_min, Z_max].
Among those candidates the patch NCC decides, with a ratio test and a left-right
(mutual best) consistency check.  ``epipolar_offset`` measures how far along the epipolar
line the right patch of a matched pair must move to best match the left one (the
front end's test for occlusion T-junctions).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.frontend.config import FrontEndConfig
from pipeline.frontend.detect import subpix_patches


@dataclass(frozen=True)
class Rectifier:
    """Rectification of a calibrated pair.

    K_l, K_r : (3, 3); D_l, D_r : (5,) distortion; R1, R2 : (3, 3) rectifying rotations;
    P1, P2 : (3, 4) rectified projections; f_rect [px] and baseline_m [m] of the
    rectified pair.
    """

    K_l: np.ndarray
    K_r: np.ndarray
    D_l: np.ndarray
    D_r: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    f_rect: float
    baseline_m: float

    @classmethod
    def from_camera_json(cls, cam: dict) -> "Rectifier":
        """From the camera.json contract (``StereoRig.to_json``)."""
        K = np.asarray(cam["K"], dtype=float)
        K_l = np.asarray(cam.get("left", {}).get("K", K), dtype=float)
        K_r = np.asarray(cam.get("right", {}).get("K", K), dtype=float)
        D = np.asarray(cam.get("distortion", [0.0] * 5), dtype=float)
        D_l = np.asarray(cam.get("left", {}).get("distortion", D), dtype=float)
        D_r = np.asarray(cam.get("right", {}).get("distortion", D), dtype=float)
        R = np.asarray(cam["right"]["R_from_cam"], dtype=float)
        T = np.asarray(cam["right"]["t_from_cam_m"], dtype=float).reshape(3, 1)
        size = (int(cam["width"]), int(cam["height"]))
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(K_l, D_l, K_r, D_r, size, R, T,
                                                     flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
        return cls(K_l, K_r, D_l, D_r, R1, R2, P1, P2, float(P1[0, 0]),
                   float(abs(P2[0, 3] / P2[0, 0])))

    def rectify(self, uv: np.ndarray, camera: str) -> np.ndarray:
        """(N, 2) rectified pixels of (N, 2) image pixels of ``camera``."""
        if len(uv) == 0:
            return np.zeros((0, 2))
        K, D, R, P = ((self.K_l, self.D_l, self.R1, self.P1) if camera == "left"
                      else (self.K_r, self.D_r, self.R2, self.P2))
        out = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), K, D, R=R, P=P)
        return out.reshape(-1, 2)

    def epipolar_direction(self, uv: np.ndarray, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """Direction of the epipolar line through image pixels uv (N, 2) [px] of ``camera``:
        (N, 2) unit vectors [image px] along which the rectified u grows at constant
        rectified v, and (N,) rectified px per image px along them (finite differences of
        :meth:`rectify`; (1, 0) and 1 for a parallel rig)."""
        if len(uv) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        uv = np.asarray(uv, np.float64)
        eps = 0.5
        r0 = self.rectify(uv, camera)
        J = np.stack([(self.rectify(uv + [eps, 0.0], camera) - r0) / eps,
                      (self.rectify(uv + [0.0, eps], camera) - r0) / eps], axis=2)
        d = np.linalg.solve(J, np.tile([1.0, 0.0], (len(uv), 1))[..., None])[..., 0]
        norm = np.linalg.norm(d, axis=1)
        return d / norm[:, None], 1.0 / norm

    def disparity_range_px(self, range_min_m: float, range_max_m: float) -> tuple[float, float]:
        """(d_min, d_max) [px] of points between the two ranges."""
        fb = self.f_rect * self.baseline_m
        return fb / range_max_m, fb / range_min_m


def patches(gray: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """(N, (2h+1)²) zero-mean, unit-norm patches centred (sub-pixel) on ``uv`` (N, 2) [px]
    (:func:`~pipeline.frontend.detect.subpix_patches`)."""
    size = 2 * half + 1
    p = subpix_patches(gray, np.asarray(uv, np.float64).reshape(-1, 2), size).reshape(-1, size * size)
    p -= p.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(p, axis=1, keepdims=True)
    return np.where(norm > 1e-12, p / np.maximum(norm, 1e-12), 0.0)


def ncc_pairs(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """(N,) NCC of row-aligned patch sets (see :func:`patches`)."""
    return np.einsum("ij,ij->i", pa, pb)


def match_stereo(rect: Rectifier, gray_l: np.ndarray, gray_r: np.ndarray,
                 uv_l: np.ndarray, uv_r: np.ndarray, cfg: FrontEndConfig,
                 disparity_px: tuple[float, float] | None = None) -> np.ndarray:
    """(M, 2) int index pairs (i_left, j_right) of matched corners.

    uv_l (Nl, 2), uv_r (Nr, 2) : corners [px] in the left / right image.
    disparity_px : (d_min, d_max) window; default from cfg.range_min_m/range_max_m.
    """
    if len(uv_l) == 0 or len(uv_r) == 0:
        return np.zeros((0, 2), dtype=int)
    W = gray_l.shape[1]
    rl, rr = rect.rectify(uv_l, "left"), rect.rectify(uv_r, "right")
    d_lo, d_hi = disparity_px or rect.disparity_range_px(cfg.range_min_m, cfg.range_max_m)
    dv = np.abs(rl[:, None, 1] - rr[None, :, 1])
    disp = rl[:, None, 0] - rr[None, :, 0]
    cand = (dv <= cfg.px(cfg.epipolar_tol_px, W)) & (disp >= d_lo) & (disp <= d_hi)
    if not cand.any():
        return np.zeros((0, 2), dtype=int)
    half = cfg.win(cfg.ncc_half_window_px, W)
    S = np.where(cand, patches(gray_l, uv_l, half) @ patches(gray_r, uv_r, half).T, -np.inf)
    pairs = []
    for i in np.flatnonzero(cand.any(axis=1)):
        order = np.argsort(S[i])[::-1]
        j = order[0]
        best = S[i, j]
        if best < cfg.ncc_min:
            continue
        second = S[i, order[1]] if len(order) > 1 else -np.inf
        if np.isfinite(second) and second > best * cfg.ncc_ratio:
            continue                                  # ambiguous along the epipolar line
        col = S[:, j]
        if int(np.argmax(col)) != i:                  # left-right consistency
            continue
        pairs.append((i, j))
    return np.asarray(pairs, dtype=int).reshape(-1, 2)


def epipolar_offset(gray_l: np.ndarray, gray_r: np.ndarray, uv_l: np.ndarray,
                    uv_r: np.ndarray, dir_r: np.ndarray, half: int, max_shift_px: float,
                    step_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Shift of the right patch along its epipolar line that best matches the left patch.

    uv_l, uv_r : (N, 2) [px] the pair's corner pixels in the left / right image;
    dir_r : (N, 2) unit direction of the epipolar line in the right image at uv_r (the
    direction of increasing rectified u).  The NCC of the left patch at uv_l with the
    right patch at uv_r + s·dir_r is evaluated for s on a grid of ``step_px`` in
    [-max_shift_px, max_shift_px] and its peak located by a parabola through the best
    grid point and its neighbours.  Returns s* (N,) [px, right image] and the peak NCC
    (N,).  The disparity of the patch (its edges and texture) is the pair's minus s*: ≈ 0
    for a corner of one surface located alike in both views; a vertex pair whose
    disparity is not its surroundings' (measured on renders: the occlusion T-junctions
    of edges at different depths, off the surface) has a mean s* away from 0.
    """
    n = len(uv_l)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    shifts = np.arange(-max_shift_px, max_shift_px + 1e-9, step_px)
    pl = patches(gray_l, uv_l, half)
    c = uv_r[:, None, :] + shifts[None, :, None] * dir_r[:, None, :]       # (N, S, 2)
    pr = patches(gray_r, c.reshape(-1, 2), half).reshape(n, len(shifts), -1)
    S = np.einsum("nk,nsk->ns", pl, pr)                                    # (N, n_shifts)
    j = np.clip(np.argmax(S, axis=1), 1, len(shifts) - 2)
    rows = np.arange(n)
    a, b, c = S[rows, j - 1], S[rows, j], S[rows, j + 1]
    curv = a - 2.0 * b + c
    frac = np.where(curv < 0, 0.5 * (a - c) / np.where(curv < 0, curv, -1.0), 0.0)
    return shifts[j] + step_px * np.clip(frac, -1.0, 1.0), b
