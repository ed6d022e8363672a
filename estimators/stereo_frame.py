"""The boundary between measurement sources and the back end.

Both the synthetic measurer and the rendered front end produce one :class:`StereoFrame`
per camera time step; everything downstream is identical in both modes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StereoFrame:
    """Triangulated feature points of one stereo pair.

    t : float — time since the start of the run [s]
    ids : (N,) int — feature ids (synthetic: model ids; rendered: front-end track ids)
    p_cam : (N, 3) float — feature points in the left-camera frame ``cam`` [m]
    cov_cam : (N, 3, 3) float — covariance of each point in ``cam`` [m^2]
    """

    t: float
    ids: np.ndarray
    p_cam: np.ndarray
    cov_cam: np.ndarray

    def __post_init__(self):
        n = len(self.ids)
        if self.p_cam.shape != (n, 3) or self.cov_cam.shape != (n, 3, 3):
            raise ValueError(f"StereoFrame at t={self.t}: shapes ids {np.shape(self.ids)}, "
                             f"p_cam {self.p_cam.shape}, cov_cam {self.cov_cam.shape} disagree")

    def as_dict(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Feature id -> (p_cam (3,), cov_cam (3, 3))."""
        return {int(i): (self.p_cam[k], self.cov_cam[k]) for k, i in enumerate(self.ids)}


@dataclass(frozen=True)
class ChaserPose:
    """What the chaser's own AOCS knows at a frame time (not target truth).

    R_chs_from_eci : (3, 3) — chaser body attitude (star tracker), eq. (26) C_i^s
    R_lvlh_from_chs : (3, 3) — chaser body to its LVLH frame, eq. (14) C_s^o
    """

    t: float
    R_chs_from_eci: np.ndarray
    R_lvlh_from_chs: np.ndarray


@dataclass(frozen=True)
class RigGeometry:
    """Fixed stereo-rig mounting known from ground calibration (paper section 2.4).

    R_cam_from_chs : (3, 3) — chs vector -> cam vector
    p_cam_chs : (3,) — origin of cam (left camera centre) in chs [m], eq. (1) rho_s^c
    """

    R_cam_from_chs: np.ndarray
    p_cam_chs: np.ndarray
