"""The stereo rig: intrinsics, mounting, projection and linear triangulation.

Conventions (DESIGN.md): ``cam`` is the left camera in OpenCV convention (x right, y down,
z along the optical axis); pixel centres sit at integer coordinates, so a centred sensor of
W x H pixels has its principal point at ((W-1)/2, (H-1)/2).  Both cameras are parallel
(paper section 6), so the right camera differs from ``cam`` only by its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators.stereo_frame import RigGeometry
from scenes.config import CameraConfig


@dataclass(frozen=True)
class StereoRig:
    """A calibrated parallel stereo pair.

    K : (3, 3) — intrinsics [px], shared by both cameras
    width, height : int — image size [px]
    R_cam_from_chs : (3, 3) — chaser-body vector -> cam vector
    c_left_chs, c_right_chs : (3,) — camera centres in the chaser body frame [m]
    """

    K: np.ndarray
    width: int
    height: int
    R_cam_from_chs: np.ndarray
    c_left_chs: np.ndarray
    c_right_chs: np.ndarray

    @classmethod
    def from_config(cls, cam: CameraConfig,
                    resolution_px: tuple[int, int] | None = None) -> "StereoRig":
        """Rig from the scenario's camera block.

        ``resolution_px`` renders the same sensor (same field of view) with fewer, larger
        pixels: the focal length in pixels scales with the width ratio.
        """
        W, H = cam.resolution_px
        f_px = cam.focal_px
        if resolution_px is not None:
            w, h = resolution_px
            if abs(w / W - h / H) > 1e-12:
                raise ValueError(f"render.resolution_px {resolution_px} must keep the "
                                 f"camera's aspect ratio {W}x{H}")
            f_px *= w / W
            W, H = w, h
        K = np.array([[f_px, 0.0, (W - 1) / 2.0],
                      [0.0, f_px, (H - 1) / 2.0],
                      [0.0, 0.0, 1.0]])
        return cls(K=K, width=int(W), height=int(H),
                   R_cam_from_chs=np.asarray(cam.R_cam_from_chs, dtype=float),
                   c_left_chs=np.asarray(cam.left_position_chs_m, dtype=float),
                   c_right_chs=np.asarray(cam.right_position_chs_m, dtype=float))

    # --- geometry -----------------------------------------------------------------------
    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.c_right_chs - self.c_left_chs))

    @property
    def t_right_from_cam(self) -> np.ndarray:
        """(3,) translation of the right camera's extrinsics: x_right = x_cam + t [m]."""
        return -self.R_cam_from_chs @ (self.c_right_chs - self.c_left_chs)

    @property
    def R_right_from_cam(self) -> np.ndarray:
        return np.eye(3)

    def extrinsics(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) mapping cam coordinates into ``camera`` ('left' or 'right') coordinates."""
        if camera == "left":
            return np.eye(3), np.zeros(3)
        if camera == "right":
            return self.R_right_from_cam, self.t_right_from_cam
        raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")

    def projection_matrix(self, camera: str) -> np.ndarray:
        """(3, 4) P = K [R | t] taking homogeneous cam points to homogeneous pixels."""
        R, t = self.extrinsics(camera)
        return self.K @ np.hstack([R, t[:, None]])

    def geometry(self) -> RigGeometry:
        """What the back end knows of the rig: mounting of ``cam`` on the chaser."""
        return RigGeometry(R_cam_from_chs=self.R_cam_from_chs, p_cam_chs=self.c_left_chs)

    # --- projection ---------------------------------------------------------------------
    def project(self, p_cam: np.ndarray, camera: str = "left") -> tuple[np.ndarray, np.ndarray]:
        """Pixels of points.

        p_cam : (N, 3) — points in cam [m]
        returns uv : (N, 2) [px] (OpenCV convention) and depth : (N,) — z in that camera [m]
        """
        R, t = self.extrinsics(camera)
        x = np.atleast_2d(p_cam) @ R.T + t
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (x[:, :2] / z[:, None]) * self.focal_px + self.K[:2, 2]
        return uv, z

    def in_image(self, uv: np.ndarray, depth: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N,) bool: in front of the camera and inside the image (pixel centres 0..W-1)."""
        u, v = uv[:, 0], uv[:, 1]
        return ((depth > 0) & (u >= -0.5 + margin_px) & (u <= self.width - 0.5 - margin_px)
                & (v >= -0.5 + margin_px) & (v <= self.height - 0.5 - margin_px))

    def projection_jacobian(self, p_cam: np.ndarray, camera: str) -> np.ndarray:
        """(N, 2, 3) d(uv)/d(p_cam) [px/m] of :meth:`project`."""
        R, t = self.extrinsics(camera)
        x = np.atleast_2d(p_cam) @ R.T + t
        f = self.focal_px
        z = x[:, 2]
        J = np.zeros((len(x), 2, 3))
        J[:, 0, 0] = f / z
        J[:, 0, 2] = -f * x[:, 0] / z**2
        J[:, 1, 1] = f / z
        J[:, 1, 2] = -f * x[:, 1] / z**2
        return J @ R

    # --- triangulation ------------------------------------------------------------------
    def triangulate(self, uv_left: np.ndarray, uv_right: np.ndarray,
                    sigma_px: float | np.ndarray = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """Linear (DLT) triangulation with first-order covariance.

        uv_left, uv_right : (N, 2) — matched pixels [px]
        sigma_px : scalar or (N,) — isotropic pixel noise of each observation (1 sigma)
        returns p_cam : (N, 3) [m] and cov_cam : (N, 3, 3) [m^2]; the covariance is
        (Σ_c J_cᵀ J_c / σ²)⁻¹ with J_c the projection Jacobian of each camera.
        """
        uv_left = np.atleast_2d(np.asarray(uv_left, dtype=float))
        uv_right = np.atleast_2d(np.asarray(uv_right, dtype=float))
        Pl, Pr = self.projection_matrix("left"), self.projection_matrix("right")
        A = np.stack([uv_left[:, [0]] * Pl[2] - Pl[0],
                      uv_left[:, [1]] * Pl[2] - Pl[1],
                      uv_right[:, [0]] * Pr[2] - Pr[0],
                      uv_right[:, [1]] * Pr[2] - Pr[1]], axis=1)      # (N, 4, 4)
        _, _, Vt = np.linalg.svd(A)
        X = Vt[:, -1, :]
        p_cam = X[:, :3] / X[:, 3:4]
        sigma = np.broadcast_to(np.asarray(sigma_px, dtype=float), (len(p_cam),))
        Jl = self.projection_jacobian(p_cam, "left")
        Jr = self.projection_jacobian(p_cam, "right")
        info = (np.einsum("nki,nkj->nij", Jl, Jl) + np.einsum("nki,nkj->nij", Jr, Jr))
        info /= (sigma**2)[:, None, None]
        cov = np.linalg.inv(info)
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        return p_cam, cov

    def to_json(self) -> dict:
        """camera.json content (DESIGN contract): K, distortion, extrinsics, baseline."""
        Rr, tr = self.extrinsics("right")
        return {
            "width": self.width, "height": self.height,
            "K": self.K.tolist(), "distortion": [0.0] * 5,
            "left": {"R_cam_from_chs": self.R_cam_from_chs.tolist(),
                     "center_chs_m": self.c_left_chs.tolist(),
                     "R_from_cam": np.eye(3).tolist(), "t_from_cam_m": [0.0, 0.0, 0.0]},
            "right": {"R_cam_from_chs": self.R_cam_from_chs.tolist(),
                      "center_chs_m": self.c_right_chs.tolist(),
                      "R_from_cam": Rr.tolist(), "t_from_cam_m": tr.tolist()},
            "baseline_m": self.baseline_m,
            "convention": "OpenCV: x right, y down, z optical axis; pixel centres at "
                          "integers; x_camera = R_from_cam @ x_cam + t_from_cam",
        }

    @classmethod
    def from_json(cls, data: dict) -> "StereoRig":
        """Inverse of :meth:`to_json` (the front end reads the rig from camera.json)."""
        return cls(K=np.asarray(data["K"], dtype=float), width=int(data["width"]),
                   height=int(data["height"]),
                   R_cam_from_chs=np.asarray(data["left"]["R_cam_from_chs"], dtype=float),
                   c_left_chs=np.asarray(data["left"]["center_chs_m"], dtype=float),
                   c_right_chs=np.asarray(data["right"]["center_chs_m"], dtype=float))
