"""The target is rigid: a map of every tracked point in one target-fixed frame.

The map frame is the camera frame at the epoch the map was (re-)anchored; each point keeps
the information-weighted mean of its observations brought into that frame (the front
end's analogue of the paper's eqs. (4)-(5), which the back end repeats in Σf,0).  Each
frame the pose of the map in the camera is fitted by RANSAC over 3-point Kabsch
solutions; a point is an inlier when its residual passes a χ²(3) gate.
"""

from __future__ import annotations

import numpy as np

from estimators.rotations import rotation_from_profile


def floor_cov(p_cam: np.ndarray, along_m: float, across_m: float | None = None) -> np.ndarray:
    """(N, 3, 3) floor covariance [m²] of points p_cam (N, 3) [m]: ``along_m`` along each
    point's line of sight, ``across_m`` (default ``along_m``) across it, where a corner's
    jump shows in its pixels (so it shrinks with the pixel size)."""
    across_m = along_m if across_m is None else across_m
    los = p_cam / np.linalg.norm(p_cam, axis=1, keepdims=True)
    return (across_m**2 * np.eye(3)
            + (along_m**2 - across_m**2) * np.einsum("ni,nj->nij", los, los))


def mahalanobis2(r: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(N,) rᵀ S⁻¹ r of residuals r (N, 3) with covariances S (N, 3, 3)."""
    return np.einsum("ni,ni->n", r, np.linalg.solve(S, r[..., None])[..., 0])


def kabsch(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising Σ w |B - (R A + t)|²: rotation and translation mapping points A
    (N, 3) in the map frame to B (N, 3) in cam [m] (Kabsch/Umeyama, no scale)."""
    w = np.ones(len(A)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    ca, cb = w @ A, w @ B
    R = rotation_from_profile(((B - cb) * w[:, None]).T @ (A - ca))   # Σ w (b − cb)(a − ca)ᵀ
    return R, cb - R @ ca


class RigidMap:
    """Feature id -> fixed coordinates in the map frame [m] with their information."""

    def __init__(self) -> None:
        self.p_map: dict[int, np.ndarray] = {}
        self.info: dict[int, np.ndarray] = {}

    def __contains__(self, fid: int) -> bool:
        return fid in self.p_map

    def __len__(self) -> int:
        return len(self.p_map)

    def clear(self) -> None:
        self.p_map.clear()
        self.info.clear()

    def remove(self, fid: int) -> None:
        self.p_map.pop(fid, None)
        self.info.pop(fid, None)

    def add_or_update(self, fid: int, p_cam: np.ndarray, cov_cam: np.ndarray,
                      R_cam_from_map: np.ndarray, t_cam: np.ndarray) -> None:
        """Fuse one observation p_cam (3,) [m] with covariance (3, 3) [m²] of ``fid``."""
        p = R_cam_from_map.T @ (p_cam - t_cam)
        C = R_cam_from_map.T @ cov_cam @ R_cam_from_map
        I_new = np.linalg.inv(C)
        if fid not in self.p_map:
            self.p_map[fid], self.info[fid] = p, I_new
            return
        I_old = self.info[fid]
        I_sum = I_old + I_new
        self.p_map[fid] = np.linalg.solve(I_sum, I_old @ self.p_map[fid] + I_new @ p)
        self.info[fid] = I_sum

    def centroid(self) -> np.ndarray:
        """(3,) mean of the mapped points [m, map frame] (zeros when empty)."""
        return np.mean(list(self.p_map.values()), axis=0) if self.p_map else np.zeros(3)

    def points(self, ids) -> np.ndarray:
        return np.array([self.p_map[int(i)] for i in ids]).reshape(-1, 3)

    def covariances(self, ids) -> np.ndarray:
        return np.array([np.linalg.inv(self.info[int(i)]) for i in ids]).reshape(-1, 3, 3)

    def residual(self, ids: np.ndarray, p_cam: np.ndarray, cov_cam: np.ndarray,
                 R_cam_from_map: np.ndarray, t_cam: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Residuals r (N, 3) [m, cam] of observations p_cam (N, 3) [m] with covariance
        cov_cam (N, 3, 3) [m²] from their map points under pose (R, t), and their covariance
        (N, 3, 3) [m²] without a floor: cov_cam + the map points' own."""
        r = p_cam - (self.points(ids) @ R_cam_from_map.T + t_cam)
        return r, cov_cam + self.covariances(ids)

    def residual_m2(self, ids: np.ndarray, p_cam: np.ndarray, cov_cam: np.ndarray,
                    R_cam_from_map: np.ndarray, t_cam: np.ndarray, floor_m: float,
                    floor_across_m: float | None = None) -> np.ndarray:
        """(N,) squared Mahalanobis distance [-] of observations p_cam (N, 3) [m, cam] with
        covariance (N, 3, 3) [m²] from their map points under pose (R, t): χ²(3) for a
        body-fixed point (map covariance and the floor added: ``floor_m`` [m] along the line
        of sight, ``floor_across_m`` across it; :func:`floor_cov`)."""
        r, S = self.residual(ids, p_cam, cov_cam, R_cam_from_map, t_cam)
        return mahalanobis2(r, S + floor_cov(p_cam, floor_m, floor_across_m))

    def fit(self, ids: np.ndarray, p_cam: np.ndarray, cov_cam: np.ndarray,
            rng: np.random.Generator, iterations: int, chi2_gate: float, floor_m: float,
            floor_across_m: float | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """RANSAC pose of the map in cam from observed mapped points.

        ids (N,), p_cam (N, 3) [m], cov_cam (N, 3, 3) [m²]; returns R_cam_from_map (3, 3),
        t_cam (3,) [m] and inlier (N,) bool, or None with fewer than 3 consistent points.
        The floor as in :meth:`residual_m2`.
        """
        n = len(ids)
        if n < 3:
            return None
        A = self.points(ids)
        S = cov_cam + self.covariances(ids) + floor_cov(p_cam, floor_m, floor_across_m)
        S_inv = np.linalg.inv(S)

        def score(R, t):
            r = p_cam - (A @ R.T + t)
            m2 = np.einsum("ni,nij,nj->n", r, S_inv, r)
            return m2 <= chi2_gate, m2

        best, best_cost = None, np.inf
        for _ in range(iterations if n > 3 else 1):
            idx = rng.choice(n, 3, replace=False)
            a = A[idx]
            if np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0])) < 1e-4:
                continue
            R, t = kabsch(a, p_cam[idx])
            inl, m2 = score(R, t)
            cost = np.sum(np.minimum(m2, chi2_gate))        # MSAC
            if cost < best_cost:
                best, best_cost = inl, cost
        if best is None or best.sum() < 3:
            return None
        inl = best
        for _ in range(3):                                   # refit on the inliers
            w = 1.0 / np.trace(S[inl], axis1=1, axis2=2)
            R, t = kabsch(A[inl], p_cam[inl], w)
            inl_new, _ = score(R, t)
            if inl_new.sum() < 3:
                break
            if np.array_equal(inl_new, inl):
                break
            inl = inl_new
        return R, t, inl
