"""The paper's measurement mode: project true features, add pixel noise, triangulate.

Paper section 6: "The coordinates of feature points in image plane are corrupted by white
Gaussian noises 0.5 pixels (1σ)"; point 1 is lost at 10 s.  This mode may use the known
feature ids (that is its definition); it never hands the estimators anything but the
triangulated points and their covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators.stereo_frame import ChaserPose, StereoFrame
from estimators.rotations import dcm_from_quat
from pipeline.progress import progress_bar
from pipeline.rig import StereoRig
from pipeline.truth import Truth
from scenes.config import Scenario

MEASUREMENT_COLUMNS = ["t", "frame", "id", "u_left", "v_left", "u_right", "v_right",
                       "x_cam", "y_cam", "z_cam",
                       "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz"]


def face_normal_body(p_body: np.ndarray) -> np.ndarray:
    """(N, 3) outward normal of the bus face a feature lies on: its dominant body axis.

    The Table 2 points all have |y| = 1.0 as their largest coordinate, so they lie on the
    -y face.  Used only by the optional visibility culling of synthetic mode.
    """
    p_body = np.atleast_2d(p_body)
    n = np.zeros_like(p_body)
    k = np.argmax(np.abs(p_body), axis=1)
    n[np.arange(len(p_body)), k] = np.sign(p_body[np.arange(len(p_body)), k])
    return n


@dataclass(frozen=True)
class FrameRecord:
    """One frame's measurements with the pixels they came from (for measurements.csv).

    uv_left, uv_right : (N, 2) [px] — noisy pixels of each measured feature
    """

    frame: StereoFrame
    uv_left: np.ndarray
    uv_right: np.ndarray

    def rows(self, k: int) -> np.ndarray:
        """(N, len(MEASUREMENT_COLUMNS)) rows of measurements.csv for frame index k."""
        f = self.frame
        c = f.cov_cam
        n = len(f.ids)
        return np.column_stack([np.full(n, f.t), np.full(n, k), f.ids, self.uv_left,
                                self.uv_right, f.p_cam, c[:, 0, 0], c[:, 0, 1], c[:, 0, 2],
                                c[:, 1, 1], c[:, 1, 2], c[:, 2, 2]])


class SyntheticMeasurer:
    """Turns the truth into :class:`StereoFrame` s the way the paper's simulation does."""

    def __init__(self, scn: Scenario, rig: StereoRig, rng: np.random.Generator):
        feats = scn.target.feature_positions()
        self.ids = np.array(sorted(feats), dtype=int)
        self.p_body = np.array([feats[i] for i in self.ids])
        self.normals = face_normal_body(self.p_body)
        self.rig = rig
        self.sigma_px = scn.camera.pixel_noise_px
        self.culling = scn.synthetic.visibility_culling
        self.image_bounds = scn.synthetic.image_bounds
        self.loss_t = {e.id: e.t_s for e in scn.synthetic.feature_loss}
        self.rng = rng

    def visible(self, t: float, R_cam_from_body: np.ndarray, p_com_cam: np.ndarray,
                uv_l, z_l, uv_r, z_r) -> np.ndarray:
        """(N,) bool: features measured at time t (in front of both cameras, inside both
        images unless ``synthetic.image_bounds`` is off, not lost, facing us if culling)."""
        ok = (z_l > 0) & (z_r > 0)
        if self.image_bounds:
            ok &= self.rig.in_image(uv_l, z_l) & self.rig.in_image(uv_r, z_r)
        ok &= np.array([t < self.loss_t.get(int(i), np.inf) for i in self.ids])
        if self.culling:
            p_cam = self.p_body @ R_cam_from_body.T + p_com_cam
            n_cam = self.normals @ R_cam_from_body.T
            ok &= np.einsum("ij,ij->i", n_cam, p_cam) < 0.0   # face turned toward the camera
        return ok

    def measure(self, t: float, R_cam_from_body: np.ndarray, p_com_cam: np.ndarray) -> FrameRecord:
        """Project, drop, add N(0, σ²) pixel noise and triangulate one stereo pair."""
        p_cam = self.p_body @ R_cam_from_body.T + p_com_cam
        uv_l, z_l = self.rig.project(p_cam, "left")
        uv_r, z_r = self.rig.project(p_cam, "right")
        ok = self.visible(t, R_cam_from_body, p_com_cam, uv_l, z_l, uv_r, z_r)
        uv_l = uv_l[ok] + self.rng.normal(0.0, self.sigma_px, (ok.sum(), 2))
        uv_r = uv_r[ok] + self.rng.normal(0.0, self.sigma_px, (ok.sum(), 2))
        if ok.any():
            p_meas, cov = self.rig.triangulate(uv_l, uv_r, self.sigma_px)
        else:
            p_meas, cov = np.zeros((0, 3)), np.zeros((0, 3, 3))
        return FrameRecord(StereoFrame(t=float(t), ids=self.ids[ok], p_cam=p_meas,
                                       cov_cam=cov), uv_l, uv_r)


def chaser_poses(truth: Truth) -> list[ChaserPose]:
    """What the chaser's AOCS reports at each frame: its own attitude (eq. 26, C_i^s) and
    its body-to-LVLH rotation C_s^o = I (it is held on its own LVLH frame).  As in the
    paper's eq. (14) the target's LVLH is taken as the chaser's (C_o^o' ≈ I, 1.5e-6 rad
    here), so nothing of the target's truth reaches the back end through this path."""
    return [ChaserPose(t=float(t), R_chs_from_eci=dcm_from_quat(q), R_lvlh_from_chs=np.eye(3))
            for t, q in zip(truth.t, truth.q_chs_from_eci)]


def measure_sequence(scn: Scenario, truth: Truth, rig: StereoRig, rng: np.random.Generator,
                     progress: bool = False) -> list[FrameRecord]:
    """Synthetic measurements for every frame of the truth."""
    m = SyntheticMeasurer(scn, rig, rng)
    steps = progress_bar(range(len(truth)), desc="measure", unit="frame", disable=not progress,
                 leave=False)
    return [m.measure(truth.t[k], truth.R_cam_from_body[k], truth.p_com_cam[k]) for k in steps]
