"""The paper's synthetic measurer: ids, feature loss, culling, and calibrated noise."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from pipeline.rig import StereoRig
from pipeline.synthetic import SyntheticMeasurer


def test_paper_mode_keeps_points_in_view(paper, paper_truth):
    """As in the paper: all six points until point 1 is lost at 10 s, then five."""
    rig = StereoRig.from_config(paper.camera)
    m = SyntheticMeasurer(paper, rig, np.random.default_rng(0))
    tr = paper_truth
    for k in range(0, len(tr), 7):
        ids = m.measure(tr.t[k], tr.R_cam_from_body[k], tr.p_com_cam[k]).frame.ids.tolist()
        assert ids == ([1, 2, 3, 4, 5, 6] if tr.t[k] < 10.0 else [2, 3, 4, 5, 6])


def test_feature_loss_and_image_bounds(paper, paper_truth):
    scn = paper.with_overrides(**{"synthetic.image_bounds": True})
    rig = StereoRig.from_config(scn.camera)
    m = SyntheticMeasurer(scn, rig, np.random.default_rng(0))
    tr = paper_truth
    ids = [m.measure(tr.t[k], tr.R_cam_from_body[k], tr.p_com_cam[k]).frame.ids.tolist()
           for k in range(0, 301)]                                    # 0 ... 30 s
    assert ids[0] == [1, 2, 3, 4, 5, 6]
    assert 1 in ids[99]                                               # 9.9 s
    assert all(1 not in i for i in ids[100:])                         # point 1 lost at 10 s
    # the rest leave only through the image border (the paper's 2.6 m field of view)
    for k, i in enumerate(ids):
        p_cam = m.p_body @ tr.R_cam_from_body[k].T + tr.p_com_cam[k]
        inside = (rig.in_image(*rig.project(p_cam, "left"))
                  & rig.in_image(*rig.project(p_cam, "right")))
        expect = [j for j, ok in zip(m.ids, inside) if ok and (j != 1 or tr.t[k] < 10.0)]
        assert i == expect


def test_visibility_culling_drops_far_face(paper, paper_truth):
    """With culling on, the -y face is dropped once it has turned away from the camera."""
    scn = paper.with_overrides(**{"synthetic.visibility_culling": True})
    rig = StereoRig.from_config(scn.camera)
    m = SyntheticMeasurer(scn, rig, np.random.default_rng(0))
    n = []
    for k in range(0, len(paper_truth), 50):
        R, p = paper_truth.R_cam_from_body[k], paper_truth.p_com_cam[k]
        n.append(len(m.measure(paper_truth.t[k], R, p).frame.ids))
        normal_cam = R @ [0.0, -1.0, 0.0]
        facing = normal_cam @ (R @ [0, -1.0, 0] + p) < 0
        assert (n[-1] > 0) == facing
    assert min(n) == 0 and max(n) == 6


def test_triangulation_error_matches_predicted_covariance(paper, paper_truth):
    """Monte Carlo: the NEES of the triangulated points against their predicted covariance
    is χ²(3) distributed; its sum over 6 points x 1500 draws lies in the 99.9 % band."""
    rig = StereoRig.from_config(paper.camera)
    m = SyntheticMeasurer(paper, rig, np.random.default_rng(42))
    R, p = paper_truth.R_cam_from_body[0], paper_truth.p_com_cam[0]
    true = m.p_body @ R.T + p
    total, dof = 0.0, 0
    for _ in range(1500):
        f = m.measure(0.0, R, p).frame
        e = f.p_cam - true[np.searchsorted(m.ids, f.ids)]
        total += np.einsum("ni,nij,nj->", e, np.linalg.inv(f.cov_cam), e)
        dof += 3 * len(e)
    lo, hi = chi2.ppf([0.0005, 0.9995], dof)
    assert lo < total < hi, (total / dof)
