"""Stereo rig: projection and triangulation against OpenCV, intrinsics conventions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pipeline.rig import StereoRig


@pytest.fixture(scope="module")
def rig(paper):
    return StereoRig.from_config(paper.camera)


def _points(rng, n=50):
    return np.column_stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-1.2, 1.2, n),
                            rng.uniform(8.0, 11.0, n)])


def test_intrinsics(rig):
    assert abs(rig.focal_px - 7812.5) < 1e-9
    assert rig.K[0, 2] == 1023.5 and rig.K[1, 2] == 1023.5        # ((W-1)/2, (H-1)/2)
    assert abs(rig.baseline_m - 0.5) < 1e-12
    # right camera sits +0.5 m along x_cam: a point at infinity has zero disparity, a near
    # point appears further left in the right image
    uv_l, _ = rig.project(np.array([[0.0, 0.0, 10.0]]), "left")
    uv_r, _ = rig.project(np.array([[0.0, 0.0, 10.0]]), "right")
    assert np.isclose(uv_l[0, 0] - uv_r[0, 0], 7812.5 * 0.5 / 10.0)


def test_frames_match_paper(paper, rig):
    """Optical axis along +y_s (flight direction), baseline along z_s (section 6)."""
    assert np.allclose(rig.R_cam_from_chs.T @ [0, 0, 1], [0, 1, 0])
    assert np.allclose(rig.R_cam_from_chs @ (rig.c_right_chs - rig.c_left_chs), [0.5, 0, 0])


@pytest.mark.parametrize("camera", ["left", "right"])
def test_projection_matches_opencv(rig, camera):
    rng = np.random.default_rng(1)
    p = _points(rng)
    R, t = rig.extrinsics(camera)
    ref, _ = cv2.projectPoints(p, cv2.Rodrigues(R)[0], t, rig.K, np.zeros(5))
    uv, depth = rig.project(p, camera)
    assert np.abs(uv - ref[:, 0, :]).max() <= 1e-9                    # [px]
    assert (depth > 0).all()


def test_triangulation_matches_opencv(rig):
    rng = np.random.default_rng(2)
    p = _points(rng)
    uv_l = rig.project(p, "left")[0] + rng.normal(0, 0.5, (len(p), 2))
    uv_r = rig.project(p, "right")[0] + rng.normal(0, 0.5, (len(p), 2))
    X = cv2.triangulatePoints(rig.projection_matrix("left"), rig.projection_matrix("right"),
                              uv_l.T.copy(), uv_r.T.copy())
    ref = (X[:3] / X[3]).T
    mine, cov = rig.triangulate(uv_l, uv_r, 0.5)
    assert np.abs(mine - ref).max() <= 1e-6                            # [m]
    assert np.all(np.linalg.eigvalsh(cov) > 0)


@settings(max_examples=40, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(5.0, 20.0))
def test_triangulation_inverts_projection(rig, x, y, z):
    p = np.array([[x, y, z]])
    est, _ = rig.triangulate(rig.project(p, "left")[0], rig.project(p, "right")[0])
    assert np.abs(est - p).max() < 1e-9 * z**2                        # [m]


def test_depth_sigma_matches_paper_note(rig):
    """DESIGN.md: one point's depth σ at 10 m with 0.5 px is about 18 mm (Z² σ / (f b))."""
    p = np.array([[0.25, 0.0, 10.0]])
    _, cov = rig.triangulate(rig.project(p, "left")[0], rig.project(p, "right")[0], 0.5)
    sz = np.sqrt(cov[0, 2, 2])
    assert abs(sz - 100 * 0.5 / (7812.5 * 0.5) * np.sqrt(2)) < 1e-3   # ~18.1 mm
    assert 0.017 < sz < 0.019


def test_reduced_resolution_keeps_field_of_view(paper):
    full = StereoRig.from_config(paper.camera)
    small = StereoRig.from_config(paper.camera, resolution_px=(256, 256))
    assert np.isclose(full.width / full.focal_px, small.width / small.focal_px)
    with pytest.raises(ValueError, match="aspect"):
        StereoRig.from_config(paper.camera, resolution_px=(256, 128))


def test_camera_json_round_trip(rig):
    back = StereoRig.from_json(rig.to_json())
    assert np.allclose(back.K, rig.K) and np.allclose(back.t_right_from_cam, rig.t_right_from_cam)
