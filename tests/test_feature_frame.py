"""Feature-frame bookkeeping (paper 3.1-3.3): the paper's case of point 1 lost at 10 s."""

import numpy as np
import pytest

from estimators.feature_frame import FeatureFrameTracker, largest_triangle
from estimators.attitude import triad
from estimators.rotations import rotvec_from_quat, quat_from_dcm
from estimators.stereo_frame import StereoFrame
from pipeline.rig import StereoRig


def paper_frames(scn, truth, rng, t_end=20.0, lost_id=1, t_lost=10.0, sigma_px=0.5):
    """Truth -> noisy triangulated frames, all six points always seen (the paper ignores
    the image border and self-occlusion), point ``lost_id`` dropped from ``t_lost``."""
    rig = StereoRig.from_config(scn.camera)
    feats = scn.target.feature_positions()
    ids = np.array(sorted(feats))
    P = np.array([feats[i] for i in ids])
    out = []
    for k, t in enumerate(truth.t[truth.t <= t_end + 1e-9]):
        keep = (ids != lost_id) | (t < t_lost)
        p = P[keep] @ truth.R_cam_from_body[k].T + truth.p_com_cam[k]
        ul, _ = rig.project(p, "left")
        ur, _ = rig.project(p, "right")
        if sigma_px > 0:
            ul = ul + rng.normal(0, sigma_px, ul.shape)
            ur = ur + rng.normal(0, sigma_px, ur.shape)
        pc, cov = rig.triangulate(ul, ur, max(sigma_px, 1e-3))
        out.append(StereoFrame(t=float(t), ids=ids[keep], p_cam=pc, cov_cam=cov))
    return out


def errors_deg(tracker_out, truth, R_body_from_feat0, method):
    e = []
    for k, m in enumerate(tracker_out):
        R_true = truth.R_cam_from_body[k] @ R_body_from_feat0
        e.append(np.rad2deg(rotvec_from_quat(quat_from_dcm(R_true.T @ m.R(method)))))
    return np.array(e)


def test_largest_triangle_rejects_collinear_and_prefers_right_angle_origin():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0, 0.001], [0, 1, 0.0]])
    o, x, p = largest_triangle(np.array([10, 11, 12, 13]), pts)
    assert o == 10 and {x, p} == {11, 13}
    assert largest_triangle(np.array([1, 2, 3]), pts[:3]) is None          # a 1:1000 sliver


def test_noise_free_frames_are_exact_and_chain_across_the_reframe(paper, paper_truth):
    frames = paper_frames(paper, paper_truth, None, t_end=12.0, sigma_px=0.0)
    tr = FeatureFrameTracker((1, 2, 3), (4, 2, 3))
    out = [tr.process(f) for f in frames]
    R_bf = triad(*(paper.target.feature_positions()[i] for i in (1, 2, 3)))
    for method in ("triad", "quest"):
        assert np.abs(errors_deg(out, paper_truth, R_bf, method)).max() < 1e-6
    assert [f.ids for f in tr.frames] == [(1, 2, 3), (4, 2, 3)]
    assert tr.frames[1].t == pytest.approx(10.0)
    # origin of feat0 (point 1) in cam, also after point 1 is gone
    p1 = paper.target.feature_positions()[1]
    k = len(frames) - 1
    np.testing.assert_allclose(out[k].origin_cam, paper_truth.R_cam_from_body[k] @ p1
                               + paper_truth.p_com_cam[k], atol=1e-6)


def test_paper_case_attitude_is_continuous_across_the_switch(paper, paper_truth):
    rng = np.random.default_rng(2014)
    frames = paper_frames(paper, paper_truth, rng, t_end=20.0)
    tr = FeatureFrameTracker((1, 2, 3), (4, 2, 3))
    out = [tr.process(f) for f in frames]
    assert [m.frame_k for m in out].index(1) == 100                        # t = 10.0 s
    R_bf = triad(*(paper.target.feature_positions()[i] for i in (1, 2, 3)))
    t = np.array([m.t for m in out])
    for method in ("triad", "quest"):
        e = errors_deg(out, paper_truth, R_bf, method)
        before, after = e[(t >= 5) & (t < 10)], e[(t >= 10) & (t < 15)]
        # no jump: the mean error moves by less than 0.5° per axis across the switch
        assert np.abs(before.mean(0) - after.mean(0)).max() < 0.5
        # the scatter stays at the single-frame level (paper Fig. 3: "vary similarly")
        assert after.std(0).max() < 1.5 and before.std(0).max() < 1.5
    # averaged coordinates of point 4 in feat0 (true: (1, 1, 0) m) to within 10 mm
    X4, _ = tr.coords([4])
    np.testing.assert_allclose(X4[0], [1.0, 1.0, 0.0], atol=0.01)


def test_young_map_reframes_instead_of_stalling():
    """A frame point lost on the frame right after Σf,0 (every point has 1 sample < 3):
    the tracker re-establishes the frame on single-sample points and keeps measuring."""
    P = np.array([[0.0, 0.0, 10.0], [1.0, 0.0, 10.0], [0.0, 1.0, 10.0], [1.0, 1.0, 10.2],
                  [0.5, -0.6, 10.1]])                                     # [m], cam
    tr = FeatureFrameTracker()

    def frame(t, ids):
        return StereoFrame(t=t, ids=np.array(ids), p_cam=P[np.array(ids) - 1],
                           cov_cam=np.tile(1e-6 * np.eye(3), (len(ids), 1, 1)))

    m0 = tr.process(frame(0.0, [1, 2, 3, 4, 5]))
    assert m0 is not None
    lost = tr.frames[0].ids[0]
    keep = [i for i in (1, 2, 3, 4, 5) if i != lost]
    for k in range(1, 4):
        m = tr.process(frame(0.1 * k, keep))
        assert m is not None and m.frame_k == 1
        # static, noise-free target: the re-established frame measures the frame-0 attitude
        assert np.abs(m.R_cam_from_feat0_triad - m0.R_cam_from_feat0_triad).max() < 1e-9


@pytest.mark.parametrize("method", ["triad", "rigid"])
def test_reframe_restarts_the_averages_and_a_point_out_of_view_waits(method):
    """TRIAD/QUEST (remap_after_reframe): at the reframe the averages restart with their
    next sample; a point out of view then is stale — left out of QUEST and of new frames —
    until it is seen again, when its average restarts too.  "rigid" never restarts."""
    rng = np.random.default_rng(4)
    P = np.array([[0.0, 0.0, 10.0], [1.0, 0.0, 10.0], [0.0, 1.0, 10.0], [1.0, 1.0, 10.2],
                  [0.5, -0.6, 10.1], [-0.4, 0.7, 9.9]])                   # [m], cam
    tr = FeatureFrameTracker(initial_ids=(1, 2, 3), reframe_ids=(4, 2, 3), method=method)

    def frame(t, ids):
        ids = np.array(ids)
        return StereoFrame(t=t, ids=ids, p_cam=P[ids - 1] + rng.normal(0, 1e-3, (len(ids), 3)),
                           cov_cam=np.tile(1e-6 * np.eye(3), (len(ids), 1, 1)))

    for k in range(10):                                    # all six, Σf,0 from 1-3
        tr.process(frame(0.1 * k, [1, 2, 3, 4, 5, 6]))
        tr.map_pending()
    n_before = tr.points[6].n
    tr.process(frame(1.0, [2, 3, 4, 5]))                   # 1 lost: reframe; 6 out of view
    tr.map_pending()
    if method == "rigid":
        assert tr.points[2].n == 11 and not tr.points[6].restart
        return
    assert len(tr.frames) == 2 and tr.frames[1].ids == (4, 2, 3)
    assert all(tr.points[i].n == 1 for i in (2, 3, 4, 5))  # restarted with this frame
    assert tr.points[6].restart and tr.points[6].n == n_before and tr._stale(6)
    others, _ = tr._quest_vectors([2, 3, 4, 5, 6])
    assert 6 not in others
    f = frame(1.1, [2, 3, 4, 5, 6])                        # 6 comes back
    tr.process(f)
    assert not tr.points[6].restart and tr.points[6].n == 1
    R, o = tr.frames[1].R_featk_from_feat0, tr.frames[1].origin_feat0
    R_cam = triad(*(f.p_cam[[2, 0, 1]])) @ R                # frame 4, 2, 3 in this frame
    sample = R_cam.T @ (f.p_cam[4] - (f.p_cam[2] - R_cam @ o))
    np.testing.assert_allclose(tr.points[6].mean, sample, atol=1e-12)


def _cloud_frame(t, ids, X_body, R_cam_from_body, p_com_cam, sigma_m=0.0, rng=None):
    p = X_body[ids] @ R_cam_from_body.T + p_com_cam
    if sigma_m:
        p = p + rng.normal(0.0, sigma_m, p.shape)
    return StereoFrame(t=t, ids=np.asarray(ids), p_cam=p,
                       cov_cam=np.tile(max(sigma_m, 1e-4) ** 2 * np.eye(3), (len(ids), 1, 1)))


def test_rigid_fit_is_exact_agrees_with_scipy_and_leaves_out_a_false_match():
    """Method "rigid": twelve body points, a second view turned 40°; noise-free the fit is
    the true attitude (≤ 1e-9 rad), equal to scipy's align_vectors on the same centroid
    vectors; one point moved 0.1 m (a false match) fails the χ² gate, is not used and
    does not enter the averages."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(4)
    X = rng.uniform(-1.0, 1.0, (12, 3))                                  # [m], body
    ids = np.arange(12)
    R1 = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    R2 = Rotation.from_rotvec([0.5, 0.4, -0.2]).as_matrix()
    c = np.array([0.2, -0.1, 10.0])
    tr = FeatureFrameTracker(method="rigid")
    m1 = tr.process(_cloud_frame(0.0, ids, X, R1, c))
    R_body_from_feat0 = R1.T @ m1.R_cam_from_feat0_rigid
    f2 = _cloud_frame(0.1, ids, X, R2, c)
    p_bad = f2.p_cam.copy()
    p_bad[5] += [0.1, 0.0, 0.0]
    X5_before = tr.coords([5])[0].copy()
    m2 = tr.process(StereoFrame(t=0.1, ids=ids, p_cam=p_bad, cov_cam=f2.cov_cam))
    R_true = R2 @ R_body_from_feat0
    d = Rotation.from_matrix(R_true.T @ m2.R_cam_from_feat0_rigid).magnitude()
    assert d < 1e-9 and 5 not in m2.used_ids and len(m2.used_ids) == 11
    keep = m2.used_ids
    V = tr.coords(keep)[0]
    W = p_bad[keep]
    ref, _ = Rotation.align_vectors(W - W.mean(0), V - V.mean(0))
    assert Rotation.from_matrix(ref.as_matrix().T @ m2.R_cam_from_feat0_rigid).magnitude() < 1e-9
    np.testing.assert_array_equal(tr.coords([5])[0], X5_before)          # not averaged in


def test_rigid_method_needs_no_three_particular_points():
    """Noisy cloud, the three Σf,0 points leave after 1 s and the rest is replaced a few
    points at a time: the rigid fit keeps measuring every frame (TRIAD may lose its chain)
    with the error at the noise level (≤ 0.25°; 0.14° seen, TRIAD 0.32°) and little drift
    between the first and last second (mean moves ≤ 0.08°; 0.04° seen, TRIAD 0.11°)."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(9)
    X = rng.uniform(-1.0, 1.0, (60, 3))
    c = np.array([0.0, 0.0, 10.0])
    w = np.deg2rad([4.0, 2.0, 1.0])
    tr = FeatureFrameTracker(method="rigid")
    errs, R_bf = [], None
    for k in range(100):
        t = 0.1 * k
        R = Rotation.from_rotvec(w * t).as_matrix()
        lo = min(k // 5, 45)                                              # a sliding window
        ids = np.arange(lo, lo + 15)
        m = tr.process(_cloud_frame(t, ids, X, R, c, 0.002, rng))
        assert m is not None and m.R_cam_from_feat0_rigid is not None
        if R_bf is None:
            o, x, p = tr.frames[0].ids
            R_bf = triad(X[o], X[x], X[p])
        errs.append(Rotation.from_matrix((R @ R_bf).T @ m.R_cam_from_feat0_rigid).as_rotvec())
    e = np.rad2deg(np.array(errs))
    assert np.abs(e).max() < 0.25
    assert np.abs(e[:10].mean(0) - e[-10:].mean(0)).max() < 0.08


def test_reidentify_gives_a_new_id_on_a_lost_mapped_point_that_points_id():
    """Method "rigid" with reidentify: point 5 leaves for 5 frames and comes back as id 100
    (a front end that lost its track); once id 100 has REID_SAMPLES samples it is taken for
    point 5 (alias, its own samples dropped) and later frames measure with 5's averaged
    coordinates.  A point at a new place (id 200) keeps its id; two lost points both
    inside the gate make it ambiguous; an alias whose point is seen in the same frame is
    dropped."""
    from scipy.spatial.transform import Rotation
    from estimators.feature_frame import REID_SAMPLES
    rng = np.random.default_rng(5)
    X = rng.uniform(-1.0, 1.0, (14, 3))
    X[12] = [1.4, 1.4, 0.0]                                      # id 200's point: new
    c = np.array([0.0, 0.0, 10.0])
    w = np.deg2rad([3.0, 2.0, 1.0])
    R = lambda t: Rotation.from_rotvec(w * t).as_matrix()        # noqa: E731

    def run(X, lost, n_frames):
        tr = FeatureFrameTracker(method="rigid", reidentify=True)
        for k in range(n_frames):
            t = 0.1 * k
            ids = [i for i in range(12) if k < 10 or i not in lost]
            raw = list(ids)
            if k >= 15:
                ids = ids + [5, 12]
                raw = raw + [100, 200]
            f = _cloud_frame(t, np.array(ids), X, R(t), c, 0.001, rng)
            f = StereoFrame(t=t, ids=np.array(raw), p_cam=f.p_cam, cov_cam=f.cov_cam)
            assert tr.process(tr.canonical(f)) is not None
        return tr

    tr = run(X, {5}, 15 + REID_SAMPLES)
    assert tr.alias == {100: 5} and 100 not in tr.points and 200 in tr.points
    n5 = tr.points[5].n
    f = tr.canonical(StereoFrame(t=9.0, ids=np.array([1, 100]), p_cam=np.zeros((2, 3)),
                                 cov_cam=np.tile(np.eye(3), (2, 1, 1))))
    assert list(f.ids) == [1, 5]
    assert tr.to_json(None)["aliases"] == {"100": 5}
    t = 1.5 + 0.1 * REID_SAMPLES
    tr.process(tr.canonical(StereoFrame(t=t, ids=np.array([0, 1, 2, 3, 100]),
                                        p_cam=X[[0, 1, 2, 3, 5]] @ R(t).T + c,
                                        cov_cam=np.tile(1e-6 * np.eye(3), (5, 1, 1)))))
    assert tr.points[5].n == n5 + 1                              # 100's sample went to 5
    both = StereoFrame(t=9.0, ids=np.array([5, 100]), p_cam=np.zeros((2, 3)),
                       cov_cam=np.tile(np.eye(3), (2, 1, 1)))
    assert sorted(tr.canonical(both).ids) == [5, 100] and tr.alias == {}
    # a second lost point 4 mm from point 5: two candidates, no alias
    X2 = X.copy()
    X2[6] = X2[5] + [0.004, 0.0, 0.0]
    tr = run(X2, {5, 6}, 15 + REID_SAMPLES)
    assert tr.alias == {} and 100 in tr.points


def _closure_tracker(old: np.ndarray, young: np.ndarray, t_old: float = 0.0,
                     t_now: float = 30.0, rng=None, sigma_m: float = 0.002):
    """A rigid tracker whose map holds ``old`` (ids 0..) last seen at t_old and ``young``
    (ids 1000..) just mapped at t_now, each averaged from 10 samples with σ = sigma_m."""
    from estimators.feature_frame import CLOSURE_EVERY, _Mapped
    rng = np.random.default_rng(0) if rng is None else rng
    tr = FeatureFrameTracker(method="rigid", reidentify=True)
    for base, pts, t in ((0, old, t_old), (1000, young, t_now)):
        for k, x in enumerate(pts):
            m = _Mapped()
            for _ in range(10):
                m.add(x + rng.normal(0.0, sigma_m, 3), t)
            tr.points[base + k] = m
    tr._last_mapped = (set(range(1000, 1000 + len(young))), t_now)
    tr._frames_since_closure_try = CLOSURE_EVERY - 1
    return tr


def test_loop_closure_moves_the_drifted_recent_map_onto_the_old_one():
    """18 corners seen again under new ids, their coordinates drifted by a 2° rotation and
    a 3.7 cm shift (beyond any per-point gate): close_loop registers them to the old map
    and moves the recent map CLOSURE_GAIN of the way back (each point within 2 mm of
    x + g (x_old − x)); the old points, last seen at the first frame, stay; a point last
    seen between then and t − CLOSURE_GAP_S moves by its share of the drift.  The closure is in
    feature_map.json.  With 5 mm noise on every averaged coordinate it still closes."""
    from scipy.spatial.transform import Rotation
    from estimators.feature_frame import CLOSURE_GAIN, _Mapped
    rng = np.random.default_rng(3)
    X = rng.uniform([-0.6, -0.6, -0.2], [0.6, 0.6, 0.2], (60, 3))
    D = Rotation.from_rotvec(np.deg2rad(2.0) * np.array([0.3, 0.5, 0.8]) / np.linalg.norm(
        [0.3, 0.5, 0.8]))
    c = X[10:28].mean(axis=0)
    drift = lambda x: D.apply(x - c) + c + np.array([0.02, -0.03, 0.01])   # noqa: E731
    tr = _closure_tracker(X, drift(X[10:28]), rng=rng)
    B_old, B_young = np.diag([1e-6, 2e-6, 1e-6]), np.diag([9e-6, 4e-6, 1.6e-5])   # [rad²]
    for i, m in tr.points.items():
        m.drift = B_old.copy() if i < 60 else B_young.copy()
    mid = _Mapped()
    mid.add(drift(X[[40]])[0], 10.5)                  # f = 10.5 / 30 of the drift
    mid.n = 10
    tr.points[500] = mid
    old_before = {i: tr.points[i].mean.copy() for i in range(60)}
    young_before = np.array([tr.points[1000 + k].mean for k in range(18)])
    mid_before = mid.mean.copy()
    lc = tr.close_loop()
    assert lc is not None and lc.n_inliers == 18 and lc.n_young == 18
    assert np.degrees(Rotation.from_matrix(lc.R).magnitude()) == pytest.approx(
        2.0 * CLOSURE_GAIN, abs=0.05)
    young_after = np.array([tr.points[1000 + k].mean for k in range(18)])
    # map drift: the young frame keeps (1 − g)² of what it grew by beyond the old one's,
    # plus the registration's covariance; the old points' stays
    grown = lc.R @ B_young @ lc.R.T - B_old
    expect = B_old + (1.0 - CLOSURE_GAIN)**2 * grown + lc.cov_theta
    assert np.allclose(tr.points[1000].drift, expect, rtol=1e-9, atol=1e-15)
    assert np.trace(tr.points[1000].drift) < 0.6 * np.trace(B_young)
    assert all(np.array_equal(tr.points[i].drift, B_old) for i in range(60))
    target = young_before + CLOSURE_GAIN * (X[10:28] - young_before)
    assert np.abs(young_after - target).max() < 0.002
    assert all(np.array_equal(tr.points[i].mean, old_before[i]) for i in range(60))
    f = 10.5 / 30.0
    assert np.linalg.norm(mid.mean - (mid_before + f * CLOSURE_GAIN * (X[40] - mid_before))) \
        < 0.002
    assert tr.to_json(None)["loop_closures"][0]["inliers"] == 18
    # map-like noise: each averaged coordinate 5 mm off per axis (the rendered run's
    # 5–13 mm): the unrefined RANSAC trials lie 1–2° off the refined fit on the same pairs
    # and are no rivals (a transform-only rival test refused 2 of these 5)
    closed = []
    for seed in range(5):
        tr = _closure_tracker(X, drift(X[10:28]), rng=np.random.default_rng(100 + seed),
                              sigma_m=0.016)
        lc = tr.close_loop()
        if lc is not None:
            closed.append(np.degrees(Rotation.from_matrix(lc.R).magnitude()))
            assert lc.n_inliers >= 9
    assert len(closed) >= 4
    assert np.allclose(closed, 2.0 * CLOSURE_GAIN, atol=0.2)


def test_loop_closure_refuses_repeated_structure_and_needless_moves():
    """A lattice (5 cm) seen again half a cell off fits two transforms equally well: no
    closure, nothing moved.  A constellation that has not drifted needs none either."""
    g = np.arange(8) * 0.05
    lattice = np.array([[x, y, 0.0] for x in g for y in g])
    inner = np.array([[x, y, 0.0] for x in g[2:6] for y in g[2:6]]) + [0.025, 0.0, 0.0]
    tr = _closure_tracker(lattice, inner, sigma_m=0.0005)
    before = {i: m.mean.copy() for i, m in tr.points.items()}
    assert tr.close_loop() is None
    assert all(np.array_equal(m.mean, before[i]) for i, m in tr.points.items())
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.6, 0.6, (40, 3))
    tr = _closure_tracker(X, X[:15], rng=rng)
    assert tr.close_loop() is None and not tr.closures


def test_map_drift_is_set_at_a_points_first_sample_and_inherited_by_the_next():
    """"rigid": a point's map drift (FeatureFrameTracker.map_drift_cov) is fixed at its
    first sample — the fit's drift (weighted mean over the fit's points) plus the attitude
    covariance it was mapped with; the first frame's points have none, later samples and
    points already mapped keep theirs, and a restarted average takes a new one."""
    from estimators.feature_frame import FeatureFrameTracker
    from estimators.stereo_frame import StereoFrame
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.6, 0.6, (12, 3)) + np.array([0.0, 0.0, 10.0])
    tr = FeatureFrameTracker(method="rigid")
    P = np.diag([4e-6, 1e-6, 9e-6])

    def frame(t, ids):
        p = X[ids] + rng.normal(0.0, 1e-4, (len(ids), 3))
        cov = np.repeat((1e-4**2 * np.eye(3))[None], len(ids), axis=0)
        m = tr.process(StereoFrame(t=t, ids=np.array(ids), p_cam=p, cov_cam=cov),
                       defer_mapping=True)
        assert m is not None
        return m

    frame(0.0, list(range(6)))                                   # Σf,0 and its points
    assert all(not tr.points[i].drift.any() for i in range(6))
    m = frame(0.1, list(range(7)))
    assert tr.map_drift_cov(m.used_ids) == pytest.approx(np.zeros((3, 3)))
    tr.map_pending(attitude_cov=P)
    assert np.allclose(tr.points[6].drift, P)                    # new: fit (0) + P
    assert all(not tr.points[i].drift.any() for i in range(6))   # mapped before: kept
    m = frame(0.2, [3, 4, 5, 6, 7])
    D = tr.map_drift_cov(m.used_ids)
    w = np.array([tr._weights(list(m.used_ids))]).ravel()
    share = w[list(m.used_ids).index(6)] / w.sum()
    assert np.allclose(D, share * P) and 0.0 < share < 1.0       # weighted mean
    tr.map_pending(attitude_cov=P)
    assert np.allclose(tr.points[7].drift, D + P)
    assert np.allclose(tr.points[6].drift, P)                    # its first sample's
    tr.points[6].restart = True                                  # a restarted average
    tr.points[6].add(X[6], 0.3, drift=2 * P)
    assert np.allclose(tr.points[6].drift, 2 * P) and tr.points[6].n == 1


def test_rigid_fits_in_one_batch_agree_with_quest_and_scipy_and_refuse_degenerate_sets():
    """``rigid_fits`` over sets of 3–25 weighted points: each rotation is the one QUEST
    (eq. 8, weights w |V||W|) and scipy's weighted align_vectors give for the same centroid
    vectors, the translation maps the weighted centroid; a collinear set and a set whose
    observations collapse onto one point give None, without disturbing the others."""
    from scipy.spatial.transform import Rotation
    from estimators.attitude import quest
    from estimators.feature_frame import rigid_fits
    rng = np.random.default_rng(11)
    A, B, w = [], [], []
    for k in range(60):
        n = int(rng.integers(3, 26))
        a = rng.normal(0.0, 0.5, (n, 3))
        R = Rotation.random(random_state=k).as_matrix()
        A.append(a)
        B.append(a @ R.T + rng.normal(0.0, 3.0, 3) + rng.normal(0.0, 0.005, (n, 3)))
        w.append(rng.uniform(0.2, 3.0, n))
    A.insert(7, np.outer(np.arange(5.0), [1.0, 2.0, -1.0]))                  # collinear
    B.insert(7, rng.normal(size=(5, 3)))
    w.insert(7, np.ones(5))
    A.insert(20, rng.normal(size=(4, 3)))                                   # B on a point
    B.insert(20, np.tile([1.0, 2.0, 3.0], (4, 1)))
    w.insert(20, np.ones(4))
    fits = rigid_fits(A, B, w)
    assert fits[7] is None and fits[20] is None
    for a, b, wk, fit in zip(A, B, w, fits):
        if fit is None:
            continue
        R, t = fit
        cA, cB = wk @ a / wk.sum(), wk @ b / wk.sum()
        V, W = a - cA, b - cB
        q = quest(W, V, wk * np.linalg.norm(V, axis=1) * np.linalg.norm(W, axis=1))
        s, _ = Rotation.align_vectors(W, V, weights=wk)
        assert Rotation.from_matrix(q.T @ R).magnitude() < 1e-9
        assert Rotation.from_matrix(s.as_matrix().T @ R).magnitude() < 1e-9
        np.testing.assert_allclose(R @ cA + t, cB, atol=1e-12)
    assert sum(f is not None for f in fits) == 60


def test_a_first_frame_of_three_points_does_not_deadlock_the_map():
    """The first frame sees three points and the next ones two of them at a time beside
    new ones (a 256² start): Σf,0 waits for a frame with START_POINTS points, so the map
    holds enough of them to fit every later frame (built on the three, it never measured
    again).  With a view of three points only, it starts after START_WAIT_FRAMES frames."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.0, 1.0, (30, 3))
    c = np.array([0.0, 0.0, 10.0])
    w = np.deg2rad([4.0, 2.0, 1.0])
    views = [[0, 1, 2], [1, 2, 5, 6, 7, 8, 9], [0, 2, 5, 6, 7, 8, 9, 10],
             [0, 1, 5, 6, 8, 9, 10, 11]] + [[5, 6, 7, 8, 9, 10, 11, 12]] * 6
    tr = FeatureFrameTracker(method="rigid")
    out = []
    for k, ids in enumerate(views):
        R = Rotation.from_rotvec(w * 0.1 * k).as_matrix()
        out.append(tr.process(_cloud_frame(0.1 * k, np.array(ids), X, R, c, 0.002, rng)))
    assert out[0] is None and all(m is not None for m in out[1:])
    assert tr.frames[0].t == pytest.approx(0.1)
    few = FeatureFrameTracker(method="rigid")
    got = [few.process(_cloud_frame(0.1 * k, np.array([0, 1, 2]), X, np.eye(3), c, 0.002, rng))
           for k in range(FeatureFrameTracker.START_WAIT_FRAMES + 2)]
    first = next(k for k, m in enumerate(got) if m is not None)
    assert first == FeatureFrameTracker.START_WAIT_FRAMES
