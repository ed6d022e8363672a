"""Bundle adjustment of the rigid map (estimators/map_adjust.py) and the tracker's loop
closure through it (FeatureFrameTracker map_adjust)."""

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from estimators.feature_frame import FeatureFrameTracker
from estimators.map_adjust import Keyframe, bundle_adjust
from estimators.stereo_frame import StereoFrame

# stereo-like covariance of a point 10 m away: 3 mm across, 15 mm along the line of sight
COV_CAM = np.diag([0.003, 0.003, 0.015]) ** 2


def _views(X, n_kf, turn_deg, see, rng, sigma=True):
    """Keyframes of a body-fixed cloud X (N, 3) [m] turning turn_deg about z over n_kf
    keyframes, 10 m in front of the camera; keyframe k sees the points see(k) (id = index),
    each with COV_CAM noise (none if not sigma).  Returns (true poses [(R, o)], keyframes
    with the true poses as their poses)."""
    poses, kfs = [], []
    L = np.linalg.cholesky(COV_CAM)
    for k in range(n_kf):
        R = Rotation.from_euler("zx", [turn_deg * k / max(n_kf - 1, 1), 20.0],
                                degrees=True).as_matrix()
        o = np.array([0.05, -0.02, 10.0])
        ids = np.asarray(see(k), int)
        p = X[ids] @ R.T + o
        if sigma:
            p = p + rng.normal(size=p.shape) @ L.T
        poses.append((R, o))
        kfs.append(Keyframe(0.1 * k, ids, p, np.repeat(COV_CAM[None], len(ids), 0), R, o))
    return poses, kfs


def _perturbed(kfs, rng, deg, m):
    """The keyframes with every pose but the first turned by ~deg and shifted by ~m."""
    out = [kfs[0]]
    for f in kfs[1:]:
        dR = Rotation.from_rotvec(np.deg2rad(deg) * rng.normal(size=3)).as_matrix()
        out.append(Keyframe(f.t, f.ids, f.p_cam, f.cov_cam, dR @ f.R_cam_from_feat0,
                            f.origin_cam + rng.normal(0.0, m, 3)))
    return out


def test_bundle_adjust_agrees_with_scipy_least_squares():
    """Without the robust weights (gate → ∞) the adjustment is the weighted least-squares
    solution: scipy's least_squares on the same residuals (rotation vectors about the
    start, the first pose held, one pair of twins) finds the same poses and points
    (0.01 mm, 1e-4°)."""
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.5, 0.5, (14, 3))
    X[11] = X[2] + [0.003, -0.002, 0.001]          # a neighbouring junction: twins below
    see = lambda k: [i for i in range(14) if (i + k) % 5 != 0]             # noqa: E731
    _, kfs = _views(X, 6, 40.0, see, rng)
    start = _perturbed(kfs, rng, 0.5, 0.01)
    X0 = {i: X[i] + rng.normal(0.0, 0.01, 3) for i in range(14)}
    twins = [(2, 11, 0.004)]                       # drawn together: (X_2 − X_11) / σ
    adj = bundle_adjust(start, X0, floor_m=0.001, gate=1e12, iterations=30, tol_m=1e-12,
                        twins=twins)
    W = np.linalg.cholesky(np.linalg.inv(COV_CAM + 0.001**2 * np.eye(3))).T

    def res(v):
        th, o, Xs = v[:15].reshape(5, 3), v[15:30].reshape(5, 3), v[30:].reshape(14, 3)
        out = []
        for k, f in enumerate(start):
            R = f.R_cam_from_feat0 if k == 0 else \
                Rotation.from_rotvec(th[k - 1]).as_matrix() @ f.R_cam_from_feat0
            ok = f.origin_cam if k == 0 else o[k - 1]
            out.append(((Xs[f.ids] @ R.T + ok - f.p_cam) @ W.T).ravel())
        out += [(Xs[a] - Xs[b]) / sg for a, b, sg in twins]
        return np.concatenate(out)

    v0 = np.concatenate([np.zeros(15), np.array([f.origin_cam for f in start[1:]]).ravel(),
                         np.array([X0[i] for i in range(14)]).ravel()])
    ref = least_squares(res, v0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    th = ref.x[:15].reshape(5, 3)
    for k in range(1, 6):
        R_ref = Rotation.from_rotvec(th[k - 1]).as_matrix() @ start[k].R_cam_from_feat0
        d = Rotation.from_matrix(R_ref.T @ adj.R_cam_from_feat0[k]).magnitude()
        assert np.degrees(d) < 1e-4
        assert np.allclose(adj.origin_cam[k], ref.x[15 + 3 * (k - 1):18 + 3 * (k - 1)],
                           atol=1e-5)
    X_ref = ref.x[30:].reshape(14, 3)
    assert np.allclose(np.array([adj.X_feat0[i] for i in range(14)]), X_ref, atol=1e-5)
    assert np.array_equal(adj.R_cam_from_feat0[0], start[0].R_cam_from_feat0)


def test_bundle_adjust_ties_a_loop_and_states_what_is_left():
    """A ring of points seen window by window over a full turn, the last keyframe seeing
    the first one's points again (a closed loop), started from poses drifted like a
    filter's (a random walk reaching 1-4°) and points mapped with them: after the
    adjustment the map's orientation, group by group of points along the ring, is 2× nearer
    the truth than where the drifted poses put it, and the rotation covariance it states
    holds each pose's error (NEES over 36 keyframes × 6 seeds about its 3 dof)."""
    nees, before, after = [], [], []
    for seed in range(6):
        rng = np.random.default_rng(10 + seed)
        X = _ring(rng)
        see = lambda k: [i for i in range(72) if (i - 2 * k) % 72 < 14]     # noqa: E731
        truth, kfs = _views(X, 37, 360.0, see, rng)          # keyframe 36 sees 0..13 again
        steps = rng.normal(0.0, np.deg2rad(0.35), (37, 3))
        steps[0] = 0.0
        walk = np.cumsum(steps, axis=0)
        start = [Keyframe(f.t, f.ids, f.p_cam, f.cov_cam,
                          f.R_cam_from_feat0 @ Rotation.from_rotvec(w).as_matrix(),
                          f.origin_cam) for f, w in zip(kfs, walk)]
        X0 = {}
        for f in start:                                      # mapped with the drifted poses
            for i, p in zip(f.ids, f.p_cam):
                X0.setdefault(int(i), f.R_cam_from_feat0.T @ (p - f.origin_cam))
        adj = bundle_adjust(start, X0, floor_m=1e-5, gate=16.27,
                            cov_keyframes=list(range(37)))
        assert adj.chi2_per_dof == pytest.approx(1.0, abs=0.15)     # the noise model holds
        for k in range(1, 37):
            # error in feat0 axes: R_est = R_true exp([δ×])
            e = Rotation.from_matrix(truth[k][0].T @ adj.R_cam_from_feat0[k]).as_rotvec()
            nees.append(e @ np.linalg.solve(adj.cov_rot_feat0[k], e))
        for g in (range(16, 30), range(30, 44), range(44, 58), range(58, 72)):
            for Xm, out in ((X0, before), (adj.X_feat0, after)):
                M = np.array([Xm[i] for i in g])
                rot, _ = Rotation.align_vectors(M - M.mean(0), X[g] - X[g].mean(0))
                out.append(np.degrees(rot.magnitude()))
    assert np.mean(before) > 1.5
    assert np.mean(after) < np.mean(before) / 2.0
    assert 3.0 / 1.5 < np.mean(nees) < 3.0 * 1.5


def test_points_left_out_of_a_keyframe_that_cannot_hold_its_pose():
    """A keyframe that sees only three points, or four points nearly on a line, has a free
    or barely held rotation: it is left out (keeps its pose) and the rest is adjusted; a
    point seen in one keyframe only is not in the result."""
    rng = np.random.default_rng(5)
    X = rng.uniform(-0.5, 0.5, (12, 3))
    X[9:12] = [[0.0, 0.0, 0.0], [0.3, 0.001, 0.0], [0.6, 0.0, 0.001]]     # a line
    seen = {0: range(9), 1: range(9), 2: [0, 1, 2], 3: [9, 10, 11, 0], 4: range(9)}
    _, kfs = _views(X, 5, 10.0, lambda k: list(seen[k]), rng)
    kfs.append(Keyframe(0.5, np.array([0, 1, 2, 3, 50]), np.vstack([kfs[0].p_cam[:4],
                        [[0.0, 0.0, 10.0]]]), np.repeat(COV_CAM[None], 5, 0),
                        kfs[0].R_cam_from_feat0, kfs[0].origin_cam))
    start = _perturbed(kfs, rng, 0.3, 0.005)
    adj = bundle_adjust(start, {}, floor_m=0.001, gate=16.27)
    for k in (2, 3):
        assert np.array_equal(adj.R_cam_from_feat0[k], start[k].R_cam_from_feat0)
    assert 50 not in adj.X_feat0 and 11 not in adj.X_feat0
    for k in (1, 4, 5):
        assert not np.array_equal(adj.R_cam_from_feat0[k], start[k].R_cam_from_feat0)


def _ring(rng, n=72):
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([0.6 * np.cos(ang), 0.6 * np.sin(ang), rng.uniform(-0.3, 0.3, n)])


@pytest.mark.parametrize("adjust", [False, True])
def test_tracker_closes_a_drifted_loop_through_the_adjustment(adjust):
    """A ring of 72 corners turning once in 360 frames, seen 14 at a time; every time a
    corner enters the view it gets a new id (as an image front end names it) and it is
    mapped with an attitude whose error grows like a filter's drift (3° by the turn's end,
    beyond the per-point re-identification), the "filter" turning with each closure as
    BackEnd._follow_closure turns it.  A revolution later the first corners return under
    new ids.  Without the adjustment the loop closure moves the recent map 0.3 of the way
    back; with it the old and new ids are twinned and every pose and point adjusted: over
    the last 60 frames the points in view lie on their true positions within 0.25° on
    average (against ≥ 0.45° left without: 0.63°), and the adjustments are in
    feature_map.json."""
    rng = np.random.default_rng(2)
    X = _ring(rng)
    tr = FeatureFrameTracker(method="rigid", reidentify=True, map_adjust=adjust)
    cov = COV_CAM / 9.0                                   # 1 mm across, 5 mm in depth
    L = np.linalg.cholesky(cov)
    axis = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])
    ids_now, next_id, follow, off = {}, 0, np.eye(3), []
    for k in range(460):
        R = Rotation.from_euler("zx", [float(k), 20.0], degrees=True).as_matrix()
        vis = [i for i in range(72) if (i - k / 5.0) % 72 < 14]
        ids_now = {i: ids_now.get(i) for i in vis}
        for i in vis:
            if ids_now[i] is None:
                ids_now[i], next_id = next_id, next_id + 1
        p = X[vis] @ R.T + [0.05, -0.02, 10.0] + rng.normal(size=(len(vis), 3)) @ L.T
        frame = tr.canonical(StereoFrame(t=0.1 * k, ids=np.array([ids_now[i] for i in vis]),
                                         p_cam=p, cov_cam=np.repeat(cov[None], len(vis), 0)))
        m = tr.process(frame, defer_mapping=True)
        assert m is not None
        if k == 0:                                  # Σf,0 of the first frame (eq. 4)
            G = R.T @ m.R_cam_from_feat0_rigid      # R_body_from_feat0
        err = Rotation.from_rotvec(np.deg2rad(3.0) * min(k, 360) / 360 * axis).as_matrix()
        tr.map_pending(R @ G @ err @ follow)        # the "filter's" drifted pose
        lc = tr.close_loop()
        if lc is not None:
            follow = follow @ lc.R.T
        if k >= 400:               # the map in view against the truth (rotation of the fit)
            B = np.array([tr.points[tr.alias.get(ids_now[i], ids_now[i])].mean for i in vis])
            A = X[vis] @ G
            rot, _ = Rotation.align_vectors(B - B.mean(0), A - A.mean(0))
            off.append(np.degrees(rot.magnitude()))
    if adjust:
        assert tr.adjustments and tr.to_json(None)["map_adjustments"]
        assert np.mean(off) < 0.25
    else:
        assert np.mean(off) > 0.45


def test_skew_of_a_stack_is_the_stack_of_skews_and_the_cross_product():
    """rotations.skew on (N, 3) (the adjustment's Jacobian) against numpy's cross product
    and the (3,) case."""
    from estimators.rotations import skew
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    S = skew(a)
    assert S.shape == (5, 3, 3)
    assert np.allclose(np.einsum("nij,nj->ni", S, b), np.cross(a, b), atol=1e-15)
    assert all(np.array_equal(S[k], skew(a[k])) for k in range(5))


def test_normal_equations_factor_without_pivoting_solves_and_refuses_a_singular_matrix():
    """``_factor`` (diagonal pivots, for the positive definite normal matrix) solves a
    sparse SPD system as scipy's spsolve does; a singular one (a free mode) is a ValueError
    naming bundle_adjust, which the tracker takes for an ill-posed adjustment."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve
    from estimators.map_adjust import _factor
    rng = np.random.default_rng(2)
    A = sp.random(300, 120, density=0.05, random_state=3, format="csr") + sp.eye(300, 120)
    H = (A.T @ A).tocsc()
    b = rng.normal(size=120)
    np.testing.assert_allclose(_factor(H).solve(b), spsolve(H, b), rtol=1e-10, atol=1e-12)
    keep = sp.diags(np.r_[np.ones(7), 0.0, np.ones(112)])      # unknown 7 left free
    with pytest.raises(ValueError, match="bundle_adjust.*singular"):
        _factor((keep @ H @ keep).tocsc())


def test_partial_pivoting_finds_the_same_adjustment_with_more_fill():
    """``satpose bench``'s reference: SuperLU's partial pivoting solves the same normal
    equations as the diagonal pivots (the same poses and points to rounding), on a map
    whose frame origin is a corner (eq. 4), which couples rotations and origins so that
    rows are interchanged and the factor fills more.  An unknown pivoting is refused."""
    from pipeline.bench import _map_problem
    kfs = _map_problem(150, 300, np.random.default_rng(4), window=0.15, turns=1.5)
    a = bundle_adjust(kfs, {}, 0.003, 16.27, 10)
    b = bundle_adjust(kfs, {}, 0.003, 16.27, 10, pivoting="partial")
    assert len(a.X_feat0) > 100 and a.X_feat0.keys() == b.X_feat0.keys()
    assert max(np.abs(a.X_feat0[i] - b.X_feat0[i]).max() for i in a.X_feat0) < 1e-9
    np.testing.assert_allclose(a.R_cam_from_feat0, b.R_cam_from_feat0, atol=1e-10)
    assert a.iterations == b.iterations
    assert b.factor_nnz > 1.1 * a.factor_nnz > 0
    n_free = (a.n_unknowns - 3 * len(a.X_feat0)) / 6
    assert n_free == int(n_free) and 100 < n_free < 150
    with pytest.raises(ValueError, match="pivoting"):
        bundle_adjust(kfs, {}, 0.003, 16.27, 10, pivoting="none")
