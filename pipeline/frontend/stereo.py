"""Stereo matching of corners along rectified epipolar lines.

The rig is rectified from camera.json with ``cv2.stereoRectify`` (so a slightly misaligned
rig still works); corner pixels are mapped into the rectified pair with
``cv2.undistortPoints``, where a match has |v_l - v_r| small and a disparity
d = u_l - u_r inside [f B / Z_max, f B / Z_min] for the expected range [Z_min, Z_max].
Among those candidates the patch NCC decides, with a ratio test and a left-right
(mutual best) consistency check.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.frontend.config import FrontEndConfig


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

    def disparity_range_px(self, range_min_m: float, range_max_m: float) -> tuple[float, float]:
        """(d_min, d_max) [px] of points between the two ranges."""
        fb = self.f_rect * self.baseline_m
        return fb / range_max_m, fb / range_min_m


def patches(gray: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """(N, (2h+1)²) zero-mean, unit-norm patches centred (sub-pixel) on ``uv``."""
    size = 2 * half + 1
    out = np.empty((len(uv), size * size), dtype=np.float64)
    for k, (u, v) in enumerate(uv):
        p = cv2.getRectSubPix(gray, (size, size), (float(u), float(v))).astype(np.float64).ravel()
        p -= p.mean()
        n = np.linalg.norm(p)
        out[k] = p / n if n > 1e-12 else 0.0
    return out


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
