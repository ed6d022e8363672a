"""Ground-truth labels of rendered frames (labels.json): pose and model corners.

Per frame and camera: the target's true pose (SPEED+ style: q_camera_from_body, scalar
first, and r_body_camera_m, the body origin = CoM in that camera [m]) and for every model
corner its true pixel (OpenCV convention) and flags:

- ``in_image``: in front of the camera and inside the image,
- ``facing``: one of the faces meeting at the corner faces the camera centre,
- ``unoccluded``: a ray from the corner to the camera centre hits no part of the model
  (trimesh ray casting in the body frame; cast for facing corners only, 0 for the rest),
- ``visible`` = all three; ``lit``: not in eclipse, a face towards the sun and the ray to
  the sun unblocked.

Layout of labels.json (written by ``pipeline/render_run.py``)::

    {"model": {"frame": "...", "corners": [{"id", "kind", "position_body_m"}, ...]},
     "frames": [{"frame": k, "t_s", "exposure_s", "lit": {"<id>": bool, ...},
                 "cameras": {"left"|"right": {"q_camera_from_body": [w, x, y, z],
                                              "r_body_camera_m": [x, y, z],
                                              "corners": [{"id", "uv_px": [u, v],
                                                           "visible", "in_image",
                                                           "facing", "unoccluded"}]}}}]}

Truth only — for evaluation; never an input of the front end or the estimators.
"""

from __future__ import annotations

import numpy as np
import trimesh

from estimators.rotations import quat_from_dcm
from pipeline.rig import StereoRig
from scenes.target import TargetModel

RAY_OFFSET_M = 2e-3      # start rays this far off the corner, outside its own faces


class CornerLabeller:
    """Projects and ray-tests the model's corners for one rig."""

    def __init__(self, model: TargetModel, rig: StereoRig):
        self.rig = rig
        corners = model.corners()
        self.ids = np.array([c[0] for c in corners], dtype=int)
        self.P_body = np.array([c[1] for c in corners])                  # (N, 3) [m]
        # (N, 3, 3) face normals per corner, zero-padded (a zero row never faces anything)
        self.normals = np.zeros((len(corners), 3, 3))
        for i, c in enumerate(corners):
            self.normals[i, :len(c[2])] = c[2]
        self.mesh: trimesh.Trimesh = model.combined()

    def _facing(self, d_body: np.ndarray) -> np.ndarray:
        """(N,) bool: a face at corner i has a positive component along d_body[i]."""
        return np.einsum("nkj,nj->nk", self.normals, d_body).max(axis=1) > 1e-9

    def _unblocked(self, d_body: np.ndarray, test: np.ndarray) -> np.ndarray:
        """(N,) bool: the ray from corner i along the unit d_body[i] leaves the model;
        only rays with ``test[i]`` are cast (False elsewhere)."""
        out = np.zeros(len(d_body), dtype=bool)
        if test.any():
            origins = self.P_body[test] + RAY_OFFSET_M * d_body[test]
            out[test] = ~self.mesh.ray.intersects_any(origins, d_body[test])
        return out

    def frame(self, R_cam_from_body: np.ndarray, p_com_cam: np.ndarray,
              sun_cam: np.ndarray, eclipse: bool) -> dict:
        """labels.json entry of one frame (see module docstring)."""
        R_body_from_cam = R_cam_from_body.T
        p_cam = self.P_body @ R_cam_from_body.T + p_com_cam                # (N, 3)
        sun_body = R_body_from_cam @ (np.asarray(sun_cam) / np.linalg.norm(sun_cam))
        d_sun = np.broadcast_to(sun_body, self.P_body.shape)
        facing_sun = self._facing(d_sun) & (not bool(eclipse))
        lit = self._unblocked(np.array(d_sun), facing_sun)
        out = {"cameras": {}, "lit": lit}
        for camera in ("left", "right"):
            R, t = self.rig.extrinsics(camera)
            c_cam = -R.T @ t
            c_body = R_body_from_cam @ (c_cam - p_com_cam)
            d = c_body - self.P_body
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            uv, depth = self.rig.project(p_cam, camera)
            in_img = self.rig.in_image(uv, depth)
            facing = self._facing(d)
            unocc = self._unblocked(d, facing)
            R_c_b = R @ R_cam_from_body
            out["cameras"][camera] = {
                "q_camera_from_body": quat_from_dcm(R_c_b),
                "r_body_camera_m": R @ p_com_cam + t,
                "uv_px": uv, "in_image": in_img, "facing": facing, "unoccluded": unocc,
                "visible": in_img & facing & unocc}
        return out


def frame_to_json(index: int, t: float, lab: dict, ids: np.ndarray, **extra) -> dict:
    """Plain-JSON form of :meth:`CornerLabeller.frame` with the corner ids spelled out.

    Pixels are rounded to 1e-4 px; ``in_image``/``facing``/``unoccluded`` are 0/1 (to keep
    a 3000-frame labels.json near 80 MB), ``visible`` is a JSON boolean.
    """
    cams = {}
    for camera, c in lab["cameras"].items():
        cams[camera] = {
            "q_camera_from_body": [float(x) for x in c["q_camera_from_body"]],
            "r_body_camera_m": [float(x) for x in c["r_body_camera_m"]],
            "corners": [{"id": int(i), "uv_px": [round(float(u), 4), round(float(v), 4)],
                         "visible": bool(vis), "in_image": int(ii), "facing": int(f),
                         "unoccluded": int(un)}
                        for i, (u, v), vis, ii, f, un in zip(ids, c["uv_px"], c["visible"],
                                                             c["in_image"], c["facing"],
                                                             c["unoccluded"])]}
    return {"frame": int(index), "t_s": float(t), **extra,
            "lit": {str(int(i)): bool(x) for i, x in zip(ids, lab["lit"])},
            "cameras": cams}


def model_json(model: TargetModel) -> dict:
    """labels.json header: every corner's id, kind and body position [m] (truth)."""
    return {"frame": "body (model / Table 2 frame, origin at the centre of mass)",
            "corners": [{"id": c.id, "kind": c.kind,
                         "position_body_m": [float(x) for x in c.position_body]}
                        for c in model.corner_list]}
