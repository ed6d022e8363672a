"""labels.json truth: poses, corner pixels and visibility, cross-checked with Mitsuba rays."""

import numpy as np
import pytest

from pipeline.labels import CornerLabeller
from pipeline.rig import StereoRig
from scenes.config import PAPER_SCENARIO, load_scenario
from scenes.target import build_target

SCN = load_scenario(PAPER_SCENARIO)
MODEL = build_target(SCN.target.model, SCN.target.features)
RIG = StereoRig.from_config(SCN.camera)


@pytest.fixture(scope="module")
def truth():
    from pipeline.truth import simulate_truth
    return simulate_truth(SCN, t=np.array([0.0, 6.0, 13.0, 21.0, 34.0]))


def test_pose_and_pixels_agree_with_cv2(truth):
    import cv2
    from estimators.rotations import dcm_from_quat
    lab = CornerLabeller(MODEL, RIG).frame(truth.R_cam_from_body[2], truth.p_com_cam[2],
                                           truth.sun_cam[2], False)
    P = np.array([p for _, p, _ in MODEL.corners()])
    for cam in ("left", "right"):
        c = lab["cameras"][cam]
        R = dcm_from_quat(c["q_camera_from_body"])
        uv, _ = cv2.projectPoints(P, cv2.Rodrigues(R)[0], c["r_body_camera_m"], RIG.K, None)
        assert np.abs(uv.reshape(-1, 2) - c["uv_px"]).max() < 1e-6    # px


def test_table2_face_visible_at_start_and_hidden_when_turned_away(truth):
    L = CornerLabeller(MODEL, RIG)
    ids = list(L.ids)
    at0 = L.frame(truth.R_cam_from_body[0], truth.p_com_cam[0], truth.sun_cam[0], False)
    R_flip = np.diag([1.0, -1.0, -1.0]) @ truth.R_cam_from_body[0]   # turned 180 deg about x
    away = L.frame(R_flip, truth.p_com_cam[0], truth.sun_cam[0], False)
    for cam in ("left", "right"):
        for fid in range(1, 7):
            assert at0["cameras"][cam]["visible"][ids.index(fid)]
            assert not away["cameras"][cam]["visible"][ids.index(fid)]
    assert at0["lit"][[ids.index(f) for f in range(1, 7)]].all()
    dark = L.frame(truth.R_cam_from_body[0], truth.p_com_cam[0], truth.sun_cam[0], True)
    assert not dark["lit"].any()


@pytest.mark.render
def test_visible_corners_are_first_hits_of_mitsuba_rays(truth):
    """Independent ray check (Mitsuba's own BVH, cam frame): visible corners are what the
    camera ray hits first; facing in-image corners flagged occluded are hidden behind
    something nearer."""
    from pipeline.render import TargetRenderer
    scn = SCN.with_overrides(**{"render.resolution_px": [64, 64], "render.spp": 1})
    r = TargetRenderer(scn, model=MODEL)
    mi = r.mi
    L = CornerLabeller(MODEL, RIG)
    # aim 1 mm inside the solid at each corner: a ray aimed at the exact corner grazes the
    # edges and may pass it in float32
    P = np.array([p - 1e-3 * n.mean(axis=0) / np.linalg.norm(n.mean(axis=0))
                  for _, p, n in MODEL.corners()])
    normals = [n for _, _, n in MODEL.corners()]
    n_vis = n_occ = 0
    for k in range(len(truth)):
        r.set_frame(truth.R_cam_from_body[k], truth.p_com_cam[k],
                    r.light_for(truth.sun_cam[k], truth.earth_cam[k], False))
        lab = L.frame(truth.R_cam_from_body[k], truth.p_com_cam[k], truth.sun_cam[k], False)
        p_cam = P @ truth.R_cam_from_body[k].T + truth.p_com_cam[k]
        for cam in ("left", "right"):
            c = lab["cameras"][cam]
            Rx, t = RIG.extrinsics(cam)
            o = -Rx.T @ t
            d = p_cam - o
            dist = np.linalg.norm(d, axis=1)
            d /= dist[:, None]
            ray = mi.Ray3f(mi.Point3f(*[np.full(len(d), o[i], np.float32) for i in range(3)]),
                           mi.Vector3f(*[d[:, i].astype(np.float32) for i in range(3)]))
            hit_t = np.array(r.scene.ray_intersect(ray).t)
            # skip views where one of the corner's faces is within 3 deg of edge-on (there
            # a ray grazing the face plane is occluded or not by float rounding) or all
            # faces are within 12 deg of edge-on
            d_body = (-d) @ truth.R_cam_from_body[k]            # corner -> camera, body
            clear = np.array([(n @ v).max() > 0.2 and np.abs(n @ v).min() > 0.05
                              for n, v in zip(normals, d_body)])
            sel = c["in_image"] & c["facing"] & clear
            vis, occ = sel & c["unoccluded"], sel & ~c["unoccluded"]
            p_hit = o + hit_t[:, None] * d
            near = np.linalg.norm(p_hit - p_cam, axis=1) < 0.03
            # visible: the first hit is on the corner's own solid (within 3 cm of the aim,
            # entered through one of its faces)
            assert np.all(near[vis] & (hit_t[vis] < dist[vis] + 1e-3)), (k, cam)
            # occluded: something else, farther than 3 cm from the corner, is hit first
            assert np.all(~near[occ] & (hit_t[occ] < dist[occ])), (k, cam)
            n_vis += vis.sum()
            n_occ += occ.sum()
    assert n_vis > 50 and n_occ > 5            # the check saw both kinds
