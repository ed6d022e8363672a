"""BackEnd + run_estimation on the paper scenario (synthetic, own truth-built frames)."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimators.rotational import ratios_from_inertia
from estimators.rotations import attitude_error, dcm_from_quat, quat_from_dcm
from pipeline.estimation import ESTIMATE_COLUMNS, run_estimation, true_feature_frame
from pipeline.io import read_csv
from pipeline.synthetic import chaser_poses
from test_feature_frame import paper_frames   # same directory (pytest prepend import mode)


def _truth_in_feat0(scn, truth, ids=(1, 2, 3)):
    R_fb, _ = true_feature_frame(scn, tuple(ids))
    q = np.array([quat_from_dcm(R_fb @ dcm_from_quat(q)) for q in truth.q_body_from_eci])
    w = truth.omega_body @ R_fb.T
    return q, w, ratios_from_inertia(R_fb @ scn.target.inertia @ R_fb.T)


def test_short_run_writes_the_contract_files(paper, paper_truth, tmp_path):
    rng = np.random.default_rng(1)
    frames = paper_frames(paper, paper_truth, rng, t_end=3.0)
    poses = chaser_poses(paper_truth)[:len(frames)]
    summary = run_estimation(paper, paper_truth, frames, poses, tmp_path, "synthetic")
    e = read_csv(tmp_path / "estimates.csv")
    assert list(e) == ESTIMATE_COLUMNS and len(e["t"]) == len(frames)
    cov = np.load(tmp_path / "covariances.npz")
    assert cov["P_kf"].shape == (31, 9, 9) and cov["P_ukf"].shape == (31, 11, 11)
    fm = json.loads((tmp_path / "feature_map.json").read_text())
    assert fm["frame_ids"] == [1, 2, 3] and len(fm["assumed_com_feat0_m"]) == 3
    assert summary["n_frames"] == 31 and summary["estimation_s"] > 0
    # rendered mode: no truth used; filters start from the first measurements
    run_estimation(paper, None, frames, poses, tmp_path / "r", "rendered")
    r = read_csv(tmp_path / "r" / "estimates.csv")
    assert np.isnan(r["ukf_q_w"][0]) and np.isfinite(r["ukf_q_w"][-1])
    assert np.isfinite(r["kf_rho_x"]).all()
    ids = json.loads((tmp_path / "r" / "feature_map.json").read_text())["frame_ids"]
    q_true, _, _ = _truth_in_feat0(paper, paper_truth, ids)       # its own largest triangle
    k = len(frames) - 1
    err = np.rad2deg(attitude_error(np.array([r[f"ukf_q_{a}"][k] for a in "wxyz"]), q_true[k]))
    assert np.abs(err).max() < 3.0                      # [deg], 3 s after a cold start


@pytest.mark.slow
def test_paper_scenario_300s(paper, paper_truth, tmp_path):
    """Propagated measurement noise (the consistent mode), TRIAD, seed 2014.

    Figures measured on this seed (docs/estimation-notes.md §13, inertia-driven process
    noise on q and ω): UKF attitude 0.40 deg, EKF 0.47 deg max over 50-300 s; rates 0.071 /
    0.095 deg/s; UKF inertia ratios 0.026 over 200-250 s; mass centre within 3 mm at 300 s.
    The attitude/rate excursions are set by the inertia ratios, not by a filter bug (see the
    notes): they start from a sphere and are wrong by up to 0.6 for ~100 s.
    """
    paper = paper.with_overrides(**{"estimation.measurement_noise": "propagated"})
    rng = np.random.default_rng(2014)
    frames = paper_frames(paper, paper_truth, rng, t_end=300.0)
    summary = run_estimation(paper, paper_truth, frames, chaser_poses(paper_truth), tmp_path,
                             "synthetic")
    # (speed is held to its figure in `satpose bench`, not here: this machine is shared)
    e = read_csv(tmp_path / "estimates.csv")
    t = e["t"]
    q_true, w_true, r_true = _truth_in_feat0(paper, paper_truth)
    win = (t >= 50) & (t <= 300)
    inertia = (t >= 200) & (t <= 250)
    # [deg], [deg/s]: issue targets 0.5 and 0.1, met by both filters on this seed (the EKF
    # with the constant q/ω process noise: 0.52 deg / 0.105 deg/s)
    limits = {"ukf": (0.5, 0.1), "ekf": (0.5, 0.1)}
    for f, (att_max, rate_max) in limits.items():
        q = np.column_stack([e[f"{f}_q_{a}"] for a in "wxyz"])
        att = np.rad2deg(np.array([attitude_error(a, b) for a, b in zip(q, q_true)]))
        w = np.column_stack([e[f"{f}_omega_{a}"] for a in "xyz"])
        assert np.abs(att[win]).max() < att_max
        assert np.rad2deg(np.abs(w - w_true)[win]).max() < rate_max
        # the propagated mode is consistent in its innovations: mean NIS (3 dof) near 3
        assert 2.5 < np.nanmean(e[f"{f}_nis"]) < 3.5
    I = np.column_stack([e[f"ukf_{r}"] for r in ("Iyy", "Izz", "Ixy", "Ixz", "Iyz")])
    # target 0.02 (met in paper noise mode, 0.010); the attitude/rate process noise of the
    # propagated mode slows the inertia convergence to 0.026 here (0.031 with a constant one)
    assert np.abs(I - r_true)[inertia].max() < 0.03
    b = np.column_stack([e[f"kf_b_{a}"] for a in "xyz"])
    b_true = np.asarray(paper.target.com_offset_b_mm) * 1e-3
    # [mm] at 300 s, target 10: ~1.5 / 2.4 / 0.1 mm (satpose run, notes §12) with the UKF's
    # predicted attitude in the KF's gain (estimation.kf.h_attitude, notes section 8);
    # 3.9 / 4.0 / 7.9 mm with the measured one, whose noise biases b along the spin axis
    assert 1e3 * np.abs(b[-1] - b_true).max() < 5.0
    # KF NIS (3 dof): 4.75 (4.87 with the measured gain, 7.8 with the lever arm r̄ alone in
    # R_kf); above 3 because the lever arm is taken at b0 = 0 with P1,0[b], which under-covers
    # the true |b| = 0.37 m (notes sections 4 and 8; 2.84 with drawn initial estimates)
    assert 3.0 < np.nanmean(e["kf_nis"]) < 6.0


def test_rendered_com_prior_covers_the_hidden_mass_centre(paper, paper_truth):
    """"extent" b prior (rendered mode): the true offset b = o_r − o_t of the centroid of
    the visible -y face points from the CoM (1.0 m behind that face) is inside the prior,
    the paper's P1,0 (σ 0.1 m) is not; the KF starts at ρ0 = z + C b0 with Cov(δρ, δb)."""
    from pipeline.estimation import build_back_end
    rng = np.random.default_rng(3)
    frames = paper_frames(paper, paper_truth, rng, t_end=0.5)
    poses = chaser_poses(paper_truth)[:len(frames)]
    be = build_back_end(paper, None, frames, "rendered")
    for f, c in zip(frames, poses):
        be.step(f, c)
    ids = tuple(be.tracker.frames[0].ids)
    _, com_feat0 = true_feature_frame(paper, ids)
    b_true = be.assumed_com - com_feat0                                   # [m], feat0
    assert np.linalg.norm(b_true) > 0.9                                   # 1 m behind
    e = b_true - be.b0
    d2_extent = e @ np.linalg.solve(be.P_bb, e)
    d2_paper = b_true @ b_true / paper.estimation.kf.P0_diag
    assert d2_extent < 9.0 and d2_paper > 50.0                            # 3σ vs ~10σ
    assert be.b0 @ b_true > 0.0                                           # shifted the right way
    P = be.kf.P
    assert np.allclose(P, P.T, atol=1e-12) and np.linalg.eigvalsh(P).min() > 0.0
    assert np.abs(P[0:3, 6:9]).max() > 1e-2                              # ρ–b correlated [m²]


def test_rendered_start_up_fits_the_rate_through_noisy_attitudes():
    """ω from a line through 15 attitudes (0.1 s apart) with 1.5° noise per axis: RMS error
    ≤ 1.2 °/s per axis (fit σ 0.9 °/s; a two-point difference over 1.4 s has 1.5 °/s,
    over 0.4 s 5.3 °/s) and NEES against its own fit covariance ≈ 3."""
    from estimators.back_end import BackEnd, BackEndConfig
    from estimators.rotational import qexp, qmul
    from estimators.stereo_frame import RigGeometry
    rng = np.random.default_rng(7)
    be = BackEnd(BackEndConfig(n_rad_s=1e-3, dt_s=0.1,
                               rig=RigGeometry(np.eye(3), np.zeros(3)), omega_init_frames=15))
    w = np.deg2rad([3.7, 1.0, 5.1])                                       # [rad/s], tgt
    q0 = qexp(np.array([0.3, -0.2, 0.5]))
    d2, errs = [], []
    for _ in range(20):
        be._att_buffer = [(0.1 * k, qmul(qmul(q0, qexp(w * 0.1 * k)),
                                        qexp(rng.normal(0, np.deg2rad(1.5), 3))))
                          for k in range(15)]
        q_end, omega, P = be._attitude_fit(be._att_buffer)
        e = omega - w
        errs.append(e)
        d2.append(e @ np.linalg.solve(P[3:6, 3:6], e))
        e_q = attitude_error(q_end, qmul(q0, qexp(w * 1.4)))
        assert np.abs(e_q).max() < np.deg2rad(2.0)
    assert np.rad2deg(np.sqrt(np.mean(np.square(errs), axis=0))).max() < 1.2   # [deg/s]
    assert 0.6 < np.mean(d2) / 3.0 < 1.6                                  # NEES ≈ 3 dof


def test_inertia_process_noise_model_decays_with_the_inertia_covariance():
    """Propagated mode, propagated_q_model="inertia": Q = floor + gain·G P_II Gᵀ from each
    filter's own state — at P0 (σ_I 0.2) the rate block is ≥ 100× the 1e-11 floor, with
    P_II shrunk 10⁴× it is within 2 % of the floor; paper mode and "constant" use the
    filter's fixed Q (None), so paper mode keeps the paper's Q2 exactly."""
    from dataclasses import replace
    from estimators.back_end import BackEnd, BackEndConfig, RotationTuning
    from estimators.rotational import RotState, qexp
    from estimators.stereo_frame import RigGeometry
    rig = RigGeometry(np.eye(3), np.zeros(3))
    tun = RotationTuning(Q_attitude_omega_propagated_diag=1e-11, propagated_q_model="inertia",
                         inertia_q_gain=10.0)
    be = BackEnd(BackEndConfig(n_rad_s=1e-3, dt_s=0.1, rig=rig, noise_mode="propagated",
                               rotation=tun))
    x = np.concatenate([qexp(np.array([0.1, 0.2, 0.3])), np.deg2rad([2.5, 5.0, 3.0]),
                        [1.0, 1.0, 0.0, 0.0, 0.0]])
    P0 = be.P0_rot
    floor = be.ekf_filter.Q_proc
    Q_early = be._q_rot(RotState(t=0.0, x=x, P=P0), 0.1)
    P_late = P0.copy()
    P_late[6:, 6:] *= 1e-4
    Q_late = be._q_rot(RotState(t=0.0, x=x, P=P_late), 0.1)
    rate = slice(3, 6)
    assert np.diag(Q_early)[rate].max() > 100 * 1e-11                    # [rad²/s²]
    assert np.allclose(np.diag(Q_late)[rate], np.diag(floor)[rate], rtol=2e-2)
    assert np.array_equal(Q_early[6:, 6:], floor[6:, 6:])               # inertia block: Q2
    for cfg in (replace(be.cfg, noise_mode="paper"),
                replace(be.cfg, rotation=replace(tun, propagated_q_model="constant"))):
        assert BackEnd(cfg)._q_rot(RotState(t=0.0, x=x, P=P0), 0.1) is None


def _cloud_frame(rig, truth, k, X, ids, rng, sigma_px):
    """StereoFrame of body points X[ids] (body [m]) at truth frame k, pixels with
    N(0, sigma_px²) noise in both cameras, triangulated."""
    from estimators.stereo_frame import StereoFrame
    p = X[ids] @ truth.R_cam_from_body[k].T + truth.p_com_cam[k]
    ul = rig.project(p, "left")[0] + rng.normal(0, sigma_px, (len(ids), 2))
    ur = rig.project(p, "right")[0] + rng.normal(0, sigma_px, (len(ids), 2))
    pc, cov = rig.triangulate(ul, ur, sigma_px)
    return StereoFrame(t=float(truth.t[k]), ids=ids, p_cam=pc, cov_cam=cov)


def _feat0_from_body(be, X):
    """R_feat0_from_body (3, 3) of the back end's Σf,0 on body points X, or None yet."""
    from estimators.attitude import triad
    if not be.tracker.frames:
        return None
    o, x, q = be.tracker.frames[0].ids
    return triad(X[o], X[x], X[q]).T


def _switch_run(paper, paper_truth, method: str, t_switch: float, n_frames: int):
    """A back end on a body-fixed cloud over the paper's truth: points A (20) are seen up
    to ``t_switch`` [s], then only points B (20), never seen before.  Returns the back end,
    its last step, the frames with an attitude, and the UKF's attitude error [°] with its
    times [s]."""
    from estimators.back_end import BackEnd, BackEndConfig
    from pipeline.estimation import mean_motion
    from pipeline.rig import StereoRig
    rng = np.random.default_rng(11)
    rig = StereoRig.from_config(paper.camera)
    X = rng.uniform(-0.8, 0.8, (40, 3))                                   # [m], body
    A, B = np.arange(20), np.arange(20, 40)
    be = BackEnd(BackEndConfig(n_rad_s=mean_motion(paper), dt_s=0.1, rig=rig.geometry(),
                               attitude_method=method, noise_mode="propagated",
                               omega_init_frames=15))
    poses = chaser_poses(paper_truth)
    err, t_all, k_meas = [], [], []
    R_fb = None
    for k in range(n_frames):
        t = paper_truth.t[k]
        ids = A if t < t_switch - 1e-9 else B
        e = be.step(_cloud_frame(rig, paper_truth, k, X, ids, rng, 0.2), poses[k])
        R_fb = _feat0_from_body(be, X) if R_fb is None else R_fb
        if e.frame_k >= 0:
            k_meas.append(k)
        if e.ukf is not None:
            q_true = quat_from_dcm(R_fb @ dcm_from_quat(paper_truth.q_body_from_eci[k]))
            err.append(np.rad2deg(attitude_error(e.ukf.q_tgt_from_eci, q_true)))
            t_all.append(t)
    return be, e, k_meas, np.array(err).reshape(-1, 3), np.array(t_all)


@pytest.mark.parametrize("method", ["rigid", "triad"])
def test_back_end_bridges_a_gap_with_no_mapped_point_in_view(paper, paper_truth, method):
    """Body-fixed cloud on the paper's truth: points A are seen up to 5 s, then only points
    B, never seen before (every mapped point out of view at once).  Without a bridge the
    tracker can never measure again; with it (FeatureFrameTracker.bridge from the filters'
    prediction) the measurements resume on the next frame, the UKF attitude does not jump
    across the switch (mean error moves ≤ 0.3°; 0.04-0.16° seen) and stays ≤ 0.5° off the
    truth (0.14° rigid, 0.23° TRIAD seen)."""
    be, e, k_meas, err, t_all = _switch_run(paper, paper_truth, method, 5.0, 100)
    assert 51 in k_meas and all(k in k_meas for k in range(52, 100))     # resumes at once
    if method == "triad":           # the re-established frame's consider term, every filter
        assert e.kf_P_consider is not None and e.ukf_P_consider is not None
    assert be.feature_map()["bridges"] and be.feature_map()["bridges"][0]["t"] == \
        pytest.approx(5.0)
    before = err[(t_all >= 3.0) & (t_all < 5.0)].mean(0)
    after = err[(t_all >= 5.5) & (t_all < 7.5)].mean(0)
    assert np.abs(before - after).max() < 0.3
    assert np.abs(err[t_all >= 3.0]).max() < 0.5


def test_a_cold_start_bridges_a_gap_before_the_filters_run(paper, paper_truth):
    """The same switch from points A to points B, but at 1.0 s: 10 attitudes, fewer than the
    15 the start-up line fit waits for.  The bridge from that line fit carries the map to
    B, so the measurements resume at once, the rotational filters start, and the UKF
    attitude is within 1° of the truth over its last second (0.09° seen); without it
    nothing is measured after 1 s and the filters never run."""
    be, _, k_meas, err, _ = _switch_run(paper, paper_truth, "rigid", 1.0, 50)
    assert all(k in k_meas for k in range(11, 50))                     # resumes at once
    assert be.feature_map()["bridges"][0]["t"] == pytest.approx(1.0)
    assert len(err) >= 20 and np.abs(err[-10:]).max() < 1.0


def test_chain_consider_covariance_is_the_state_seen_from_a_turned_frame():
    """A state re-expressed in feat0' (R_cam_from_feat0' = R_cam_from_feat0 exp([δ×]), exact
    rotations) differs from the original by e = state_residual; with chain_cov = δ δᵀ the
    consider covariance is e eᵀ to first order (signs and cross terms checked)."""
    from estimators.back_end import chain_consider_covariance
    from estimators.rotational import (inertia_matrix, qexp, qmul, ratios_from_inertia,
                                       state_residual)
    from scipy.spatial.transform import Rotation
    x = np.concatenate([qexp(np.array([0.3, -0.1, 0.2])), np.deg2rad([3.0, -5.0, 2.0]),
                        [1.3, 1.2, 0.3, 0.25, 0.15]])
    delta = np.array([2e-5, -3e-5, 1e-5])                                # [rad]
    E = Rotation.from_rotvec(delta).as_matrix()                          # exp([δ×])
    J = E.T @ inertia_matrix(x[7:12]) @ E
    x_turned = np.concatenate([qmul(x[0:4], qexp(delta)), E.T @ x[4:7],
                               ratios_from_inertia(J)])
    e = state_residual(x, x_turned)                                      # truth ⊖ estimate
    Pc = chain_consider_covariance(x_turned, np.outer(delta, delta))
    np.testing.assert_allclose(Pc, np.outer(e, e), atol=1e-3 * np.abs(np.outer(e, e)).max())


def test_reframe_error_covariance_matches_monte_carlo():
    """FeatureFrameTracker._reframe_error_cov (first order, eq. 10) against the scatter of δ
    over 4000 draws of the three averaged coordinates: within 10 % per diagonal entry."""
    from estimators.attitude import triad
    from estimators.feature_frame import FeatureFrameTracker
    rng = np.random.default_rng(5)
    X = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.1]])    # [m], feat0
    CX = np.stack([np.diag([4e-6, 9e-6, 2.5e-5])] * 3)                    # [m²]
    P = FeatureFrameTracker._reframe_error_cov(X, CX)
    R0 = triad(*X)
    d = []
    for _ in range(4000):
        Xk = X + np.array([rng.multivariate_normal(np.zeros(3), C) for C in CX])
        M = R0 @ triad(*Xk).T                                             # exp([δ×])
        d.append([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    S = np.cov(np.array(d).T / 2.0)
    np.testing.assert_allclose(np.diag(P), np.diag(S), rtol=0.1)


def test_a_filter_whose_covariance_breaks_stops_alone(paper, paper_truth, tmp_path):
    """A UKF update that raises CovarianceError (forced here) stops the UKF only: the run
    finishes, the UKF's rows after it are empty, the EKF and KF go on, and the failure
    (time, message) is in feature_map.json and in the report's metrics."""
    from estimators.covariance import CovarianceError
    from estimators.rotational import RotationalUKF
    rng = np.random.default_rng(1)
    frames = paper_frames(paper, paper_truth, rng, t_end=3.0)
    poses = chaser_poses(paper_truth)[:len(frames)]
    orig = RotationalUKF.update

    def update(self, s, q, R=None):
        if s.t > 2.0:
            raise CovarianceError(f"ukf update t={s.t:.3f}s: covariance is not PD (forced)")
        return orig(self, s, q, R)
    RotationalUKF.update = update
    try:
        run_estimation(paper, paper_truth, frames, poses, tmp_path, "synthetic")
    finally:
        RotationalUKF.update = orig
    e = read_csv(tmp_path / "estimates.csv")
    t = e["t"]
    assert np.isfinite(e["ukf_q_w"][t <= 2.0 + 1e-9]).all() and np.isnan(e["ukf_q_w"][t > 2.05]).all()
    assert np.isfinite(e["ekf_q_w"]).all() and np.isfinite(e["kf_rho_x"]).all()
    fail = json.loads((tmp_path / "feature_map.json").read_text())["filter_failures"]
    assert list(fail) == ["ukf"] and fail["ukf"]["t"] == pytest.approx(2.1)
    assert "forced" in fail["ukf"]["error"]


def test_filters_follow_a_loop_closure_without_a_jump(paper):
    """BackEnd._follow_closure after the map moved by X -> D X + d: the attitude becomes
    R_eci_from_tgt Dᵀ and ω rotates with the axes, so the attitude the state predicts 1 s on
    is its old prediction seen through the moved map (the inertia ratios, learnt over the
    whole record, stay); the KF's eq. (17) residual C (r̄ + b) is unchanged for points that
    moved with the map (C' = C Dᵀ); the covariances rotate (D P Dᵀ)."""
    from scipy.spatial.transform import Rotation
    from estimators.back_end import BackEnd, BackEndConfig
    from estimators.feature_frame import LoopClosure
    from estimators.rotational import RotState, fx
    from estimators.translational import KFState
    from pipeline.estimation import mean_motion
    from pipeline.rig import StereoRig
    rng = np.random.default_rng(8)
    be = BackEnd(BackEndConfig(n_rad_s=mean_motion(paper), dt_s=0.1,
                               rig=StereoRig.from_config(paper.camera).geometry(),
                               attitude_method="rigid", noise_mode="propagated",
                               loop_closure=True))
    ratios = np.array([1.0, 1.0, 0.0, 0.0, 0.0])                 # spherical: any axes
    q = Rotation.random(random_state=1).as_quat(scalar_first=True)
    w = np.deg2rad([3.0, -2.0, 5.0])
    A = rng.normal(size=(11, 11))
    P = 1e-4 * A @ A.T
    be.ukf = RotState.from_parts(0.0, q, w, ratios, P)
    be.ekf = RotState.from_parts(0.0, q, w, ratios, P)
    x_kf = np.concatenate([[0.1, -20.0, 0.3], [0.0, 0.01, 0.0], [0.05, -0.1, 0.2]])
    B = rng.normal(size=(9, 9))
    be.kf = KFState(t=0.0, x=x_kf, P=1e-4 * B @ B.T)
    be.assumed_com = np.array([0.2, 0.4, -0.1])
    P_kf, b0, P_bb = be.kf.P.copy(), np.array([0.0, 0.1, -0.2]), np.diag([1e-2, 4e-2, 9e-2])
    be.b0, be.P_bb = b0.copy(), P_bb.copy()
    D = Rotation.from_rotvec(np.deg2rad([1.0, -2.0, 1.5])).as_matrix()
    d = np.array([0.03, -0.02, 0.05])
    be._follow_closure(LoopClosure(t_s=0.0, R=D, t=d, n_inliers=10, n_young=12, n_old=50,
                                   cov_theta=np.zeros((3, 3)), cov_t=np.zeros((3, 3)),
                                   centroid=np.zeros(3), n_moved=0))
    old = RotState.from_parts(0.0, q, w, ratios, P)
    R_et = lambda s: dcm_from_quat(s.q_eci_from_tgt)                       # noqa: E731
    T = np.eye(11)
    T[0:3, 0:3] = T[3:6, 3:6] = D
    for new in (be.ekf, be.ukf):
        assert np.allclose(R_et(new), R_et(old) @ D.T, atol=1e-12)
        assert np.allclose(new.omega_tgt, D @ w, atol=1e-15)
        assert np.array_equal(new.ratios, ratios)
        assert np.allclose(new.P, T @ P @ T.T, atol=1e-15)
        xo, xn = fx(old.x, 1.0, substeps=50), fx(new.x, 1.0, substeps=50)
        assert np.allclose(dcm_from_quat(xn[0:4]), dcm_from_quat(xo[0:4]) @ D.T, atol=1e-9)
    T9 = np.eye(9)
    T9[6:9, 6:9] = D
    assert np.allclose(be.kf.P, T9 @ P_kf @ T9.T, atol=1e-15)
    assert np.allclose(be.P_bb, D @ P_bb @ D.T, atol=1e-15)
    assert np.allclose(be.b0, D @ b0 + (np.eye(3) - D) @ be.assumed_com - d, atol=1e-15)
    # eq. (17): points X moved with the map, C_t^o seen through the moved map = C Dᵀ
    C = Rotation.random(random_state=2).as_matrix()
    X = rng.uniform(-0.5, 0.5, (6, 3))
    o_r = be.assumed_com
    before = C @ (X.mean(axis=0) - o_r + x_kf[6:9])
    after = C @ D.T @ ((X @ D.T + d).mean(axis=0) - o_r + be.kf.x[6:9])
    assert np.allclose(after, before, atol=1e-12)
    assert np.allclose(be.kf.x[0:6], x_kf[0:6])
    # a map adjustment: the attitude follows the points in view (D), the mass centre the
    # whole map's rigid move (D_map, d_map)
    D_map = Rotation.from_rotvec(np.deg2rad([-0.5, 0.3, 0.8])).as_matrix()
    d_map = np.array([-0.01, 0.004, 0.02])
    b_before, R_before = be.kf.x[6:9].copy(), R_et(be.ukf)
    be._follow_closure(LoopClosure(t_s=0.0, R=D, t=d, n_inliers=10, n_young=12, n_old=50,
                                   cov_theta=np.zeros((3, 3)), cov_t=np.zeros((3, 3)),
                                   centroid=np.zeros(3), n_moved=0, R_map=D_map,
                                   t_map=d_map))
    assert np.allclose(R_et(be.ukf), R_before @ D.T, atol=1e-12)
    assert np.allclose(be.kf.x[6:9], D_map @ b_before + (np.eye(3) - D_map) @ o_r - d_map,
                       atol=1e-15)


def test_loop_closure_key_reaches_the_back_end_in_rendered_rigid_mode_only(paper):
    """estimation.loop_closure: on in rendered mode (rigid fit) by default, off with the
    key, and never for TRIAD/QUEST (their reframe chain has no map to move)."""
    from pipeline.estimation import build_back_end
    assert build_back_end(paper, None, [], "rendered").cfg.loop_closure
    off = paper.with_overrides(**{"estimation.loop_closure": False})
    assert not build_back_end(off, None, [], "rendered").cfg.loop_closure
    quest = paper.with_overrides(**{"estimation.attitude_method_rendered": "quest"})
    assert not build_back_end(quest, None, [], "rendered").cfg.loop_closure


def test_loop_closure_seed_key_seeds_the_registrations_draws(paper):
    """estimation.loop_closure_seed: the tracker's RANSAC draws come from that seed (0 by
    default), so one set of measurements can be estimated again under another draw; a
    negative seed is refused, naming the key."""
    from pipeline.estimation import build_back_end
    from scenes.config import ScenarioError

    def draws(scn):
        return build_back_end(scn, None, [], "rendered").tracker._rng.integers(1 << 30, size=4)

    assert paper.estimation.loop_closure_seed == 0
    assert np.array_equal(draws(paper), np.random.default_rng(0).integers(1 << 30, size=4))
    five = paper.with_overrides(**{"estimation.loop_closure_seed": 5})
    assert np.array_equal(draws(five), np.random.default_rng(5).integers(1 << 30, size=4))
    assert not np.array_equal(draws(five), draws(paper))
    with pytest.raises(ScenarioError, match="estimation.loop_closure_seed"):
        paper.with_overrides(**{"estimation.loop_closure_seed": -1})


def test_map_adjust_key_reaches_the_tracker_in_rendered_rigid_mode_with_loop_closure(paper):
    """estimation.map_adjust: the tracker adjusts the map at loop closures only in rendered
    mode with the rigid fit and the loop closure on; a TRIAD/QUEST tracker refuses it."""
    from estimators.feature_frame import FeatureFrameTracker
    from pipeline.estimation import build_back_end
    on = paper.with_overrides(**{"estimation.map_adjust": True})
    assert build_back_end(on, None, [], "rendered").tracker.map_adjust
    off = paper.with_overrides(**{"estimation.map_adjust": False})
    assert not build_back_end(off, None, [], "rendered").tracker.map_adjust
    no_lc = on.with_overrides(**{"estimation.loop_closure": False})
    assert not build_back_end(no_lc, None, [], "rendered").tracker.map_adjust
    quest = on.with_overrides(**{"estimation.attitude_method_rendered": "quest"})
    assert not build_back_end(quest, None, [], "rendered").tracker.map_adjust
    with pytest.raises(ValueError, match="map_adjust needs method 'rigid'"):
        FeatureFrameTracker(method="triad", map_adjust=True)


def test_kf_map_drift_consider_is_the_mass_centre_seen_from_a_turned_map():
    """A map turned by δ about its points' centroid X̄ (exact rotation) holds the points
    where the cameras see them (C' (X' − X̄) = C (X − X̄) with the fit's C' = C exp(−[δ×])ᵀ),
    so the mass centre's LVLH position is unchanged while its map coordinates, and b =
    o_r − o_t with them, move: with drift_cov = δ δᵀ the consider term's b block is that
    move's outer product to first order, and its ρ, ρ̇ blocks are zero."""
    from estimators.back_end import kf_map_drift_consider_covariance
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.8, 0.8, (8, 3)) + [0.0, -0.9, 0.0]          # points on one side
    o_t, o_r = np.array([0.05, 0.1, -0.03]), X.mean(axis=0) + [0.0, 0.3, 0.0]
    Xc = X.mean(axis=0)
    delta = np.array([3e-5, -2e-5, 4e-5])                              # [rad]
    E = Rotation.from_rotvec(-delta).as_matrix()                       # exp(−[δ×])
    C = Rotation.random(random_state=5).as_matrix()
    X_t, o_t_t = Xc + (X - Xc) @ E.T, Xc + E @ (o_t - Xc)
    C_t = C @ E.T
    np.testing.assert_allclose((X_t - Xc) @ C_t.T, (X - Xc) @ C.T, atol=1e-15)
    np.testing.assert_allclose(C_t @ (o_t_t - Xc), C @ (o_t - Xc), atol=1e-15)
    b, b_t = o_r - o_t, o_r - o_t_t
    e = b_t - b
    lever = (Xc - o_r) + b                                              # r̄ + b
    P = kf_map_drift_consider_covariance(lever, np.outer(delta, delta))
    np.testing.assert_allclose(P[6:9, 6:9], np.outer(e, e), atol=1e-4 * np.abs(e).max() ** 2)
    assert not P[0:6].any() and not P[:, 0:6].any()


def test_map_drift_consider_covers_the_error_of_a_map_that_turns_over(paper, paper_truth):
    """Rigid mode on a body-fixed cloud seen ~10 points at a time, each for 4 s, a new one
    every 0.4 s, so that the points of Σf,0's frame leave by 4 s and the map turns over
    three times in 15 s.  Each generation of points is mapped with the UKF's attitude and
    carries its error for good: without the consider term the UKF states σ ~0.03° while
    its error over seeds is ~0.3° (NEES ~10³); with it (map_drift_consider) the stated σ
    is of the error's size (the RMS over seeds 0.6–3× it: 1.6–2.1× seen; without, 10–14×)
    and the estimate is the same to the bit (reported, never fed back)."""
    from estimators.back_end import BackEnd, BackEndConfig
    from pipeline.estimation import mean_motion, rot_covariance
    from pipeline.rig import StereoRig
    rig = StereoRig.from_config(paper.camera)
    poses = chaser_poses(paper_truth)
    n_frames, life, every = 151, 4.0, 0.4
    out, kf = {False: [], True: []}, {False: [], True: []}
    for seed in range(5):
        for consider in (False, True):
            rng = np.random.default_rng(seed)
            X = rng.uniform(-0.8, 0.8, (60, 3))                          # [m], body
            born = np.arange(60) * every - (life - every)
            be = BackEnd(BackEndConfig(n_rad_s=mean_motion(paper), dt_s=0.1,
                                       rig=rig.geometry(), attitude_method="rigid",
                                       noise_mode="propagated", omega_init_frames=15,
                                       map_drift_consider=consider))
            R_fb = None
            for k in range(n_frames):
                t = paper_truth.t[k]
                ids = np.flatnonzero((born <= t + 1e-9) & (t < born + life - 1e-9))
                e = be.step(_cloud_frame(rig, paper_truth, k, X, ids, rng, 0.3), poses[k])
                R_fb = _feat0_from_body(be, X) if R_fb is None else R_fb
            q_true = quat_from_dcm(R_fb @ dcm_from_quat(paper_truth.q_body_from_eci[k]))
            err = attitude_error(e.ukf.q_tgt_from_eci, q_true)
            sig = np.sqrt(np.diag(rot_covariance(e, "ukf")[:3, :3]))
            out[consider].append((e.ukf.x.copy(), err, sig))
            kf[consider].append((e.kf.x.copy(), e.kf_P_consider))
    for (x0, _, _), (x1, _, _) in zip(out[False], out[True]):
        assert np.array_equal(x0, x1)                                # the estimate: same
    for (x0, P0), (x1, P1) in zip(kf[False], kf[True]):
        assert np.array_equal(x0, x1) and P0 is None                 # the KF's too
        lam = np.linalg.eigvalsh(P1[6:9, 6:9])          # rank 2: nothing along the lever
        assert lam[0] > -1e-12 * lam[2] and lam[1] > 0 and not P1[0:6].any()
    rms = np.sqrt(np.mean([o[1] ** 2 for o in out[True]], axis=0))
    for consider, lo, hi in ((False, 5.0, np.inf), (True, 0.6, 3.0)):
        ratio = rms / np.median([o[2] for o in out[consider]], axis=0)
        assert np.all((ratio > lo) & (ratio < hi)), (consider, ratio)


def test_map_drift_noise_weighs_a_drifted_map_down_and_only_where_asked(paper, paper_truth):
    """estimation.map_drift_noise on §22's turning-over cloud (the map frame drifts as each
    generation is mapped): it hands the EKF/UKF the attitude noise plus the map drift of
    the last fit, so their innovations are smaller against what they are told (UKF NIS
    lower over the second half) and the estimate differs; off, it is the default's to the
    bit; the scenario key reaches the back end in rigid mode only."""
    from estimators.back_end import BackEnd, BackEndConfig
    from pipeline.estimation import build_back_end, mean_motion
    from pipeline.rig import StereoRig
    rig = StereoRig.from_config(paper.camera)
    poses = chaser_poses(paper_truth)
    life, every = 4.0, 0.4
    out = {}
    for name, more in (("default", {}), ("off", {"map_drift_noise": False}),
                       ("on", {"map_drift_noise": True})):
        rng = np.random.default_rng(3)
        X = rng.uniform(-0.8, 0.8, (60, 3))
        born = np.arange(60) * every - (life - every)
        be = BackEnd(BackEndConfig(n_rad_s=mean_motion(paper), dt_s=0.1, rig=rig.geometry(),
                                   attitude_method="rigid", noise_mode="propagated",
                                   omega_init_frames=15, map_drift_consider=True, **more))
        nis = []
        for k in range(121):
            t = paper_truth.t[k]
            ids = np.flatnonzero((born <= t + 1e-9) & (t < born + life - 1e-9))
            e = be.step(_cloud_frame(rig, paper_truth, k, X, ids, rng, 0.3), poses[k])
            nis.append(e.ukf_nis)
        out[name] = (e.ukf.x.copy(), np.array(nis), np.trace(be._map_drift))
    assert out["off"][2] > 0                              # the map frame has drifted
    assert np.array_equal(out["default"][0], out["off"][0])
    assert not np.array_equal(out["on"][0], out["off"][0])
    late = slice(60, None)
    assert np.nanmean(out["on"][1][late]) < np.nanmean(out["off"][1][late])
    on = paper.with_overrides(**{"estimation.map_drift_noise": True})
    assert not build_back_end(paper, None, [], "rendered").cfg.map_drift_noise
    assert build_back_end(on, None, [], "rendered").cfg.map_drift_noise
    quest = on.with_overrides(**{"estimation.attitude_method_rendered": "quest"})
    assert not build_back_end(quest, None, [], "rendered").cfg.map_drift_noise


def test_kf_gain_attitude_key_reaches_the_back_end_per_mode(paper):
    """estimation.kf.h_attitude_rendered: the KF's gain takes the UKF's predicted attitude
    in rendered mode by default (notes section 23), the measured one with the key."""
    from pipeline.estimation import build_back_end
    assert build_back_end(paper, None, [], "rendered").cfg.kf_h_attitude == "predicted"
    off = paper.with_overrides(**{"estimation.kf.h_attitude_rendered": "measured"})
    assert build_back_end(off, None, [], "rendered").cfg.kf_h_attitude == "measured"


def test_map_drift_consider_key_reaches_the_back_end_in_rendered_rigid_mode_only(paper):
    from pipeline.estimation import build_back_end
    assert build_back_end(paper, None, [], "rendered").cfg.map_drift_consider
    off = paper.with_overrides(**{"estimation.map_drift_consider": False})
    assert not build_back_end(off, None, [], "rendered").cfg.map_drift_consider
    quest = paper.with_overrides(**{"estimation.attitude_method_rendered": "quest"})
    assert not build_back_end(quest, None, [], "rendered").cfg.map_drift_consider


def test_rendered_translation_process_noise_key_sets_rho_and_rate_entries_only(paper,
                                                                              paper_truth):
    """estimation.kf.Q_translation_rendered: Q1's ρ, ρ̇ entries in rendered mode (b keeps
    Q_diag); synthetic mode and an unset key keep Q_diag on all nine (notes section 24)."""
    from pipeline.estimation import build_back_end
    q_b = paper.estimation.kf.Q_diag
    off = paper.with_overrides(**{"estimation.kf.Q_translation_rendered": None})
    assert np.array_equal(build_back_end(off, None, [], "rendered").kf_filter.Q_proc,
                          q_b * np.eye(9))
    on = paper.with_overrides(**{"estimation.kf.Q_translation_rendered": 3e-6})
    Q = build_back_end(on, None, [], "rendered").kf_filter.Q_proc
    assert np.array_equal(Q, np.diag([3e-6] * 6 + [q_b] * 3))
    frames = paper_frames(paper, paper_truth, np.random.default_rng(0), t_end=0.3)
    syn = build_back_end(on, paper_truth, frames, "synthetic")
    assert np.array_equal(syn.kf_filter.Q_proc, q_b * np.eye(9))


def test_measurement_bias_keys_reach_the_rendered_kf_only(paper, paper_truth):
    """estimation.kf.z_bias_rendered_mm / z_bias_tau_rendered_s: the rendered KF carries
    the Gauss–Markov bias of z (notes section 24); 0 mm, and synthetic mode, carry none."""
    from pipeline.estimation import build_back_end
    kf = build_back_end(paper, None, [], "rendered").kf_filter
    assert (kf.bias_sigma_m, kf.bias_tau_s) == (0.005, 20.0)
    off = paper.with_overrides(**{"estimation.kf.z_bias_rendered_mm": 0.0})
    assert build_back_end(off, None, [], "rendered").kf_filter.bias_sigma_m == 0.0
    frames = paper_frames(paper, paper_truth, np.random.default_rng(0), t_end=0.3)
    assert build_back_end(paper, paper_truth, frames, "synthetic").kf_filter.bias_sigma_m == 0.0


def _cloud_back_ends(paper, paper_truth, n_frames, noise_px=0.02, **flags):
    """The re-filter tests' body-fixed cloud (30 points within ±0.8 m, ``noise_px`` noise):
    (frames, chaser poses, back_end) with back_end() a rigid back end with propagated noise,
    loop closure, map adjustment and ``flags``."""
    from estimators.back_end import BackEnd, BackEndConfig
    from pipeline.estimation import mean_motion
    from pipeline.rig import StereoRig
    rng = np.random.default_rng(5)
    rig = StereoRig.from_config(paper.camera)
    X = rng.uniform(-0.8, 0.8, (30, 3))                                   # [m], body
    frames = [_cloud_frame(rig, paper_truth, k, X, np.arange(30), rng, noise_px)
              for k in range(n_frames)]

    def back_end():
        return BackEnd(BackEndConfig(n_rad_s=mean_motion(paper), dt_s=0.1, rig=rig.geometry(),
                                     attitude_method="rigid", noise_mode="propagated",
                                     omega_init_frames=15, loop_closure=True,
                                     map_adjust=True, **flags))
    return frames, chaser_poses(paper_truth), back_end


def test_kf_refilter_undoes_what_a_shifted_generation_taught_the_kf(paper, paper_truth):
    """BackEnd._refilter_kf (estimation.kf_refilter): a body-fixed cloud seen for 8 s by two
    back ends on the same frames.  In one, half the map is shifted by 25 mm at 3 s (what a
    generation mapped in a sparse phase carries, notes §26) and its KF's b goes wrong by
    millimetres; set back to the other's map, the re-filter brings its b and ρ to the
    other's re-filtered ones, and on an unchanged map the re-filter reproduces the online
    KF (the records hold what eq. (17) needs)."""
    frames, poses, back_end = _cloud_back_ends(paper, paper_truth, 80, kf_refilter=True)
    good, bad = back_end(), back_end()
    shift = np.array([0.025, -0.015, 0.02])
    for k, f in enumerate(frames):
        good.step(f, poses[k])
        if k == 30:
            for i in range(15, 30):
                bad.tracker.points[i].mean = bad.tracker.points[i].mean + shift
        bad.step(f, poses[k])
    online = good.kf
    b_off = np.abs(bad.kf.x[6:9] - online.x[6:9]).max()
    assert b_off > 2e-3                                   # the shifted half taught it
    # the unchanged map: the re-filter is the online filter (coordinates exact to ~µm; H
    # takes each record's attitude re-fitted, ~0.01° from the one measured then)
    assert good._refilter_kf()
    assert np.allclose(good.kf.x, online.x, atol=2e-5)
    assert np.allclose(good.kf.P, online.P, rtol=0.02, atol=1e-12)    # H from a re-fit C
    # the shifted half set back ("adjusted"): the same KF as the good one's
    for i, m in good.tracker.points.items():
        bad.tracker.points[i].mean = m.mean.copy()
    assert bad._refilter_kf()
    assert np.abs(bad.kf.x[6:9] - good.kf.x[6:9]).max() < 0.05 * b_off
    assert np.abs(bad.kf.x[0:3] - good.kf.x[0:3]).max() < 0.05 * b_off
    # (P keeps each record's stated noise, which the shifted half's scatter had raised)
    assert np.allclose(bad.b0, good.b0) and np.allclose(bad.P_bb, good.P_bb)


def test_rotation_refilter_forms_the_filters_again_from_the_adjusted_map(paper, paper_truth):
    """BackEnd._refilter_rot (estimation.rotation_refilter): the body-fixed cloud of the KF
    re-filter's test, two back ends on the same frames.  In one, half the map is turned by
    0.4° at 3 s (a generation mapped with a wrong attitude, inside the rigid gate), which
    its fits then read as an attitude step that the rate and ratios learn; set back to the
    other's map, the re-filter brings its EKF and UKF to the other's re-filtered ones.  On an unchanged map the re-filter reproduces the online
    filters (each attitude re-fitted to nearly the coordinates it was measured with)."""
    from dataclasses import replace as dc_replace
    from estimators.rotational import qconj, qlog, qmul
    frames, poses, back_end = _cloud_back_ends(paper, paper_truth, 80, rot_refilter=True)
    good, bad = back_end(), back_end()
    turn = Rotation.from_rotvec(np.radians(0.4) * np.array([0.6, -0.8, 0.0])).as_matrix()
    for k, f in enumerate(frames):
        good.step(f, poses[k])
        if k == 30:                       # half the map turned 0.4° about its centroid
            pts = bad.tracker.points
            c = np.mean([pts[i].mean for i in range(15, 30)], axis=0)
            for i in range(15, 30):
                pts[i].mean = c + turn @ (pts[i].mean - c)
        bad.step(f, poses[k])
    angle = lambda a, b: np.degrees(np.linalg.norm(qlog(qmul(qconj(a.x[0:4]), b.x[0:4]))))
    online = {name: getattr(good, name) for name in ("ekf", "ukf")}
    off = {name: np.abs(getattr(bad, name).x[4:] - online[name].x[4:]).max()
           for name in ("ekf", "ukf")}
    off_deg = {name: angle(getattr(bad, name), online[name]) for name in ("ekf", "ukf")}
    assert min(off.values()) > 0.1 and min(off_deg.values()) > 0.05   # the turned half
    assert good._refilter_rot()
    for name, st in online.items():
        new = getattr(good, name)
        assert new.t == st.t
        assert angle(new, st) < 0.01                                    # [deg]
        assert np.allclose(new.x[4:7], st.x[4:7], atol=2e-5)            # [rad/s]
        sig = np.sqrt(np.diag(st.P))
        assert np.all(np.abs(new.x[7:12] - st.x[7:12]) < 0.05 * sig[6:11])
        assert np.allclose(np.sqrt(np.diag(new.P)), np.sqrt(np.diag(st.P)), rtol=0.05)
    for i, m in good.tracker.points.items():
        bad.tracker.points[i].mean = m.mean.copy()
    assert bad._refilter_rot()
    for name in ("ekf", "ukf"):
        b, g = getattr(bad, name), getattr(good, name)
        assert angle(b, g) < 0.01 * off_deg[name]
        assert np.abs(b.x[4:] - g.x[4:]).max() < 0.01 * off[name]
    # the record must grow by rot_refilter_growth before the next one
    assert not good._refilter_rot()
    # an adjustment's closure re-filters the EKF/UKF (_follow_closure), once the log has
    # grown; a closure that only moved the recent part (no R_map) does not
    from estimators.feature_frame import LoopClosure
    I3, z3 = np.eye(3), np.zeros(3)
    moved_only = LoopClosure(8.0, I3, z3, 10, 10, 10, 1e-12 * I3, 1e-12 * I3, z3, 10)
    for cl, expect in ((moved_only, 80), (dc_replace(moved_only, R_map=I3, t_map=z3), 100)):
        for k in range(80, 100):
            good._log.append(good._log[-1])
        good._rot_refiltered_n = 80
        good._follow_closure(cl)
        assert good._rot_refiltered_n == expect
        del good._log[80:]
    # before the growth is due, an adjustment that moves the view by
    # rot_refilter_min_move_deg or more re-filters, a smaller move does not
    good.cfg = dc_replace(good.cfg, rot_refilter_min_move_deg=0.2)
    for deg, expect in ((0.1, 80), (0.3, 85)):
        R = Rotation.from_rotvec(np.radians(deg) * np.array([0.0, 0.0, 1.0])).as_matrix()
        for k in range(80, 85):
            good._log.append(good._log[-1])
        good._rot_refiltered_n = 80
        good._follow_closure(dc_replace(moved_only, R=R, R_map=I3, t_map=z3))
        assert good._rot_refiltered_n == expect
        del good._log[80:]


def test_rotation_refilter_leaves_out_an_attitude_the_filter_cannot_hold(paper, paper_truth,
                                                                        monkeypatch):
    """REFILTER_NIS_GATE: one record in the middle of the re-filter's history re-fitted 5°
    off (what a 3-point record on moved coordinates can give) is left out, and both filters
    come out as without it.  With the gate open the same record either throws a filter off
    or breaks its re-filter (its covariance stops being positive definite), which then
    keeps the state it had."""
    import estimators.back_end as back_end_module
    from dataclasses import replace as dc_replace
    from estimators.rotational import qconj, qlog, qmul
    frames, poses, back_end = _cloud_back_ends(paper, paper_truth, 60, rot_refilter=True)
    be = back_end()
    for k, f in enumerate(frames):
        be.step(f, poses[k])

    def refiltered(log):
        be._log, be._rot_refiltered_n = log, 0
        ok = be._refilter_rot()
        return ok, {name: getattr(be, name) for name in ("ekf", "ukf")}
    ok, clean = refiltered(list(be._log))
    assert ok
    j = 40
    rec = be._log[j]
    c = rec.p_cam.mean(axis=0)
    turn = Rotation.from_rotvec(np.radians(5.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    bad = list(be._log)
    bad[j] = dc_replace(rec, p_cam=c + (rec.p_cam - c) @ turn.T)
    angle = lambda a, b: np.degrees(np.linalg.norm(qlog(qmul(qconj(a.x[0:4]), b.x[0:4]))))
    ok, gated = refiltered(bad)
    assert ok
    for name, st in gated.items():
        assert angle(st, clean[name]) < 1e-3                            # [deg]
        assert np.abs(st.x[4:7] - clean[name].x[4:7]).max() < 1e-5     # [rad/s]
        sig = np.sqrt(np.diag(clean[name].P))
        assert np.all(np.abs(st.x[7:12] - clean[name].x[7:12]) < 0.05 * sig[6:11])
    monkeypatch.setattr(back_end_module, "REFILTER_NIS_GATE", np.inf)
    _, opened = refiltered(bad)
    for name, st in opened.items():
        assert st is gated[name] or angle(st, clean[name]) > 0.05


def test_a_large_adjustment_move_refilters_the_filters_that_lag_the_view(paper, paper_truth):
    """estimation.rotation_refilter_min_move_deg: the body-fixed cloud (0.5 px), two back
    ends on the same frames.  In one the whole map drifts 0.02° a frame over 3-6 s (a sparse
    phase's drift), and its filters follow it with a lag.  An adjustment sets the map back
    (the view moves 0.6°): turning the filters by that move (``_follow_closure`` below the
    threshold) leaves them off by the lag; above it, the re-filter gives the other back
    end's filters re-filtered on its own map (notes §31)."""
    import copy
    from dataclasses import replace as dc_replace
    from estimators.feature_frame import LoopClosure, rigid_fit
    from estimators.rotational import qconj, qlog, qmul
    frames, poses, back_end = _cloud_back_ends(paper, paper_truth, 60, noise_px=0.5,
                                               rot_refilter=True, rot_refilter_min_move_deg=0.2)
    good, bad = back_end(), back_end()
    step = Rotation.from_rotvec(np.radians(0.02) * np.array([0.0, 0.6, 0.8])).as_matrix()
    for k, f in enumerate(frames):
        good.step(f, poses[k])
        if k >= 30:
            pts = bad.tracker.points
            c = np.mean([m.mean for m in pts.values()], axis=0)
            for m in pts.values():
                m.mean = c + step @ (m.mean - c)
        bad.step(f, poses[k])
    ids = sorted(good.tracker.points)
    A = np.array([bad.tracker.points[i].mean for i in ids])
    for i in ids:
        bad.tracker.points[i].mean = good.tracker.points[i].mean.copy()
    D, d = rigid_fit(A, np.array([good.tracker.points[i].mean for i in ids]))
    I3, z3 = np.eye(3), np.zeros(3)
    lc = LoopClosure(6.0, D, d, 10, 10, 10, 1e-12 * I3, 1e-12 * I3, A.mean(axis=0), 30,
                     R_map=D, t_map=d)
    assert good._refilter_rot()                       # the target: its own map, re-filtered
    turned = copy.deepcopy(bad)
    turned.cfg = dc_replace(turned.cfg, rot_refilter_min_move_deg=np.inf)
    for be in (bad, turned):
        be._rot_refiltered_n = len(be._log)           # the growth is not due
        be._follow_closure(lc)
    assert bad._rot_refiltered_n == len(bad._log)
    angle = lambda a, b: np.degrees(np.linalg.norm(qlog(qmul(qconj(a.x[0:4]), b.x[0:4]))))
    for name in ("ekf", "ukf"):
        target, lagged, new = (getattr(be, name) for be in (good, turned, bad))
        lag = angle(lagged, target)
        lag_rate = np.abs(lagged.x[4:7] - target.x[4:7]).max()
        assert lag > 0.05 and lag_rate > 1e-3         # [deg], [rad/s]
        assert angle(new, target) < 0.02 * lag
        assert np.abs(new.x[4:7] - target.x[4:7]).max() < 0.02 * lag_rate


def test_kf_refilter_key_reaches_the_back_end_with_map_adjust_only(paper):
    """estimation.kf_refilter: on in rendered rigid mode with the map adjustment; off with
    the key off, without map_adjust or loop_closure, or with TRIAD/QUEST attitude."""
    from pipeline.estimation import build_back_end
    on = paper.with_overrides(**{"estimation.map_adjust": True, "estimation.kf_refilter": True})
    assert build_back_end(on, None, [], "rendered")._refilter
    quest = on.with_overrides(**{"estimation.attitude_method_rendered": "quest"})
    assert not build_back_end(quest, None, [], "rendered")._refilter
    for key in ("estimation.kf_refilter", "estimation.map_adjust", "estimation.loop_closure"):
        off = on.with_overrides(**{key: False})
        assert not build_back_end(off, None, [], "rendered")._refilter


def test_rotation_refilter_key_reaches_the_rendered_back_end_with_map_adjust_only(paper,
                                                                                 paper_truth):
    """estimation.rotation_refilter: on in rendered rigid mode with the map adjustment (the
    scenario's default); off with the key off, without map_adjust or loop_closure, with
    TRIAD/QUEST attitude, and in synthetic mode (the filters start from the truth's state)."""
    from pipeline.estimation import build_back_end
    be = build_back_end(paper, None, [], "rendered")
    assert be._rot_refilter and be.cfg.rot_refilter_growth == 0.25
    assert be.cfg.rot_refilter_min_move_deg == 0.2
    quest = paper.with_overrides(**{"estimation.attitude_method_rendered": "quest"})
    assert not build_back_end(quest, None, [], "rendered")._rot_refilter
    for key in ("estimation.rotation_refilter", "estimation.map_adjust",
                "estimation.loop_closure"):
        off = paper.with_overrides(**{key: False})
        assert not build_back_end(off, None, [], "rendered")._rot_refilter
    frames = paper_frames(paper, paper_truth, np.random.default_rng(0), t_end=0.3)
    rigid = paper.with_overrides(**{"estimation.attitude_method": "rigid"})
    assert not build_back_end(rigid, paper_truth, frames, "synthetic")._rot_refilter


def test_rigid_fit_record_names_each_point_by_the_id_handed_in(paper, paper_truth):
    """StepEstimate.fit_ids / fit_X_feat0_m (map_fits.npz): each point of the rigid fit
    under the id of its row as handed in, with the map coordinates the fit read — also on
    a frame where two new ids alias to one mapped id and canonical() keeps only the first
    row, so that the rows after it are one place off their canonical ids."""
    from estimators.back_end import BackEnd, BackEndConfig
    from estimators.stereo_frame import StereoFrame
    from pipeline.estimation import mean_motion
    from pipeline.rig import StereoRig
    rng = np.random.default_rng(5)
    rig = StereoRig.from_config(paper.camera)
    X = rng.uniform(-0.8, 0.8, (20, 3))
    ids = np.arange(20)
    be = BackEnd(BackEndConfig(n_rad_s=mean_motion(paper), dt_s=0.1, rig=rig.geometry(),
                               attitude_method="rigid", noise_mode="propagated",
                               omega_init_frames=15))
    poses = chaser_poses(paper_truth)
    for k in range(30):
        e = be.step(_cloud_frame(rig, paper_truth, k, X, ids, rng, 0.2), poses[k])
        assert e.fit_ids is None or np.array_equal(np.sort(e.fit_ids),
                                                   np.intersect1d(e.fit_ids, ids))
    f = _cloud_frame(rig, paper_truth, 30, X, ids, rng, 0.2)
    # point 5's row handed in as new ids 1000 and 1001, both taken for point 5
    order = [0, 1, 2, 3, 4, 5, 6, 7, 5, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
    raw = np.array([1000 if j == 5 else 1001 if j == 8 else i
                    for j, i in enumerate(order)])
    frame = StereoFrame(t=f.t, ids=raw, p_cam=np.asarray(f.p_cam)[order],
                        cov_cam=np.asarray(f.cov_cam)[order])
    be.tracker.alias.update({1000: 5, 1001: 5})
    before = {i: p.mean.copy() for i, p in be.tracker.points.items()}
    e = be.step(frame, poses[30])
    assert e.fit_ids is not None and 1000 in e.fit_ids and 1001 not in e.fit_ids
    assert 5 not in e.fit_ids and len(e.fit_ids) >= 15
    for j, Xj in zip(e.fit_ids, e.fit_X_feat0_m):
        np.testing.assert_array_equal(Xj, before[be.tracker.alias.get(int(j), int(j))])
