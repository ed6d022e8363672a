"""Monte Carlo harness: initial estimation errors drawn from the filters' P0
(pipeline.estimation.drawn_initial_state), and the KF model terms found with it: the frame
chain's consider covariance on b and the predicted attitude in the KF's H (back_end.py)."""

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from estimators.back_end import BackEnd, RotationTuning, kf_chain_consider_covariance
from estimators.rotational import is_rigid_body_inertia, ratios_from_inertia
from estimators.rotations import attitude_error, dcm_from_quat, quat_from_dcm, skew
from estimators.translational import TranslationalKF
from pipeline.cli import main
from pipeline.estimation import (build_back_end, drawn_initial_state, synthetic_initial_state,
                                 true_feature_frame)
from pipeline.synthetic import chaser_poses
from test_feature_frame import paper_frames   # same directory (pytest prepend import mode)


def _errors(scn, truth, s, R_fb, k0=0):
    """(9,), (11,) errors of an InitialState in the KF's and the EKF/UKF's error states."""
    q_true = quat_from_dcm(R_fb @ dcm_from_quat(truth.q_body_from_eci[k0]))
    b_true = np.asarray(scn.target.com_offset_b_mm) * 1e-3
    e_kf = np.r_[s.rho_lvlh - truth.rho_lvlh[k0], s.rhodot_lvlh - truth.rhodot_lvlh[k0],
                 s.b_tgt - b_true]
    e_rot = np.r_[attitude_error(s.q_tgt_from_eci, q_true),
                  s.omega_tgt - R_fb @ truth.omega_body[k0],
                  s.inertia_ratios - ratios_from_inertia(R_fb @ scn.target.inertia @ R_fb.T)]
    return e_kf, e_rot


def test_drawn_initial_errors_follow_each_filters_P0_and_leave_the_truth_alone(paper,
                                                                                paper_truth):
    """800 draws: the whitened errors L⁻¹ e (P0 = L Lᵀ) of the KF and of δθ, δω have mean 0
    and covariance I (tolerance ~5σ of the sample statistics), mean NEES = dof; the inertia
    ratios start as a rigid body; the truth is not modified."""
    R_fb, _ = true_feature_frame(paper, (1, 2, 3))
    before = {k: getattr(paper_truth, k).copy() for k in
              ("rho_lvlh", "rhodot_lvlh", "q_body_from_eci", "omega_body")}
    scn_before = paper.model_dump()
    rng = np.random.default_rng(7)
    E_kf, E_rot = zip(*(_errors(paper, paper_truth, drawn_initial_state(
        paper, paper_truth, R_fb, 0, rng), R_fb) for _ in range(800)))
    r = paper.estimation.rotation
    P0_rot = RotationTuning(P0_attitude_omega_diag=r.P0_attitude_omega_diag,
                            P0_inertia_diag=r.P0_inertia_diag).matrices()[0]
    E_rot = np.array(E_rot)
    for E, P0 in ((np.array(E_kf), paper.estimation.kf.P0_diag * np.eye(9)),
                  (E_rot[:, :6], P0_rot[:6, :6])):
        n, d = E.shape
        U = np.linalg.solve(np.linalg.cholesky(P0), E.T).T
        assert np.abs(U.mean(axis=0)).max() < 5 / np.sqrt(n)
        assert np.abs(np.cov(U.T) - np.eye(d)).max() < 5 * np.sqrt(2 / n)
        assert np.mean(np.sum(U**2, axis=1)) == pytest.approx(d, abs=5 * np.sqrt(2 * d / n))
    # the ratios: N(0, P_II) conditioned on a rigid body — every start is one, and the
    # condition narrows the draw (mean whitened square below 5, the unconditioned value)
    J = R_fb @ paper.target.inertia @ R_fb.T
    ratios_true = ratios_from_inertia(J)
    assert all(is_rigid_body_inertia(ratios_true + e) for e in E_rot[:, 6:])
    U_I = E_rot[:, 6:] / np.sqrt(P0_rot[6, 6])
    assert 0.5 < np.mean(np.sum(U_I**2, axis=1)) < 5 - 5 * np.sqrt(10 / len(U_I))
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(paper_truth, k), v)
    assert paper.model_dump() == scn_before


def test_a_normal_run_keeps_the_papers_initial_errors_and_only_the_harness_draws(paper,
                                                                                  paper_truth):
    frames = paper_frames(paper, paper_truth, np.random.default_rng(1), t_end=1.0)
    R_fb, _ = true_feature_frame(paper, (1, 2, 3))
    assert paper.montecarlo.initial_estimate == "paper"            # the default
    s_paper = build_back_end(paper, paper_truth, frames, "synthetic").cfg.initial_state
    s_ref = synthetic_initial_state(paper, paper_truth, R_fb, 0)
    for a, b in zip(s_paper.__dict__.values(), s_ref.__dict__.values()):
        assert (a is None and b is None) or np.array_equal(a, b)
    e_kf, _ = _errors(paper, paper_truth, s_paper, R_fb)
    np.testing.assert_allclose(e_kf[:3], 0.3, atol=1e-12)          # position_err0_mm = 300

    def drawn(seed):
        scn = paper.with_overrides(**{"montecarlo.initial_estimate": "drawn", "run.seed": seed})
        return build_back_end(scn, paper_truth, frames, "synthetic").cfg.initial_state
    a, b, c = drawn(3), drawn(3), drawn(4)
    np.testing.assert_array_equal(a.rho_lvlh, b.rho_lvlh)          # reproducible per seed
    assert not np.allclose(a.rho_lvlh, c.rho_lvlh)                 # new draw per seed
    assert not np.allclose(a.rho_lvlh, s_paper.rho_lvlh)
    # rendered mode never sees the truth, so it cannot draw around it
    scn = paper.with_overrides(**{"montecarlo.initial_estimate": "drawn"})
    with pytest.raises(ValueError, match="synthetic mode only"):
        build_back_end(scn, None, frames, "rendered")
    res = CliRunner().invoke(main, ["run", "--mode", "rendered", "--duration", "0.1",
                                    "--set", "montecarlo.initial_estimate=drawn"])
    assert res.exit_code == 2 and "synthetic mode only" in res.output


def test_kf_chain_sensitivity_tracks_the_error_of_a_turned_frame():
    """Eq. (17) with a frozen chain error δ (C' = C exp([δ×]) in z and in H), noise-free,
    CW dynamics: the KF's error x̂ − x equals S δ at every step to first order in δ, with S
    from kf_chain_sensitivity_update, and S tends to its fixed point [0; 0; [(r̄ + b)×]]
    (b converges to b + [(r̄ + b)×] δ, ρ untouched).  The consider covariance is S Σ Sᵀ."""
    from estimators.back_end import kf_chain_sensitivity_update
    from estimators.translational import KFState, measurement_matrix
    rng = np.random.default_rng(3)
    n, dt = 1.1e-3, 0.1
    kf = TranslationalKF(n, 1e-8 * np.eye(9), 1e-6 * np.eye(3))
    Phi, _ = kf.discretise(dt)
    b, r_bar = np.array([-0.1, 0.2, -0.3]), np.array([0.05, -1.0, 0.1])    # [m], tgt
    delta = np.array([2e-4, -1e-4, 3e-4])                                   # [rad]
    E = Rotation.from_rotvec(delta).as_matrix()
    x = np.r_[0.1, -9.9, 0.2, 1e-3, 0.0, -1e-3, b]                          # truth
    s = KFState(t=0.0, x=x.copy(), P=1e-2 * np.eye(9))
    S = np.zeros((9, 3))
    for k, C in enumerate(Rotation.random(400, random_state=rng).as_matrix()):
        if k:
            x, s, S = Phi @ x, kf.predict(s, dt), Phi @ S
        rho_i = C @ (r_bar + b) - x[:3]         # mean point, so that z = ρ − C b at δ = 0
        Cp = C @ E
        z = Cp @ r_bar - rho_i
        H = measurement_matrix(Cp)
        K = np.linalg.solve(H @ s.P @ H.T + kf.R_meas, H @ s.P).T
        s, _ = kf.update(s, z, Cp)
        S = kf_chain_sensitivity_update(S, K, H, -C @ skew(r_bar + b))
        e = s.x - x
        np.testing.assert_allclose(e, S @ delta, atol=2e-3 * np.abs(S @ delta).max() + 1e-9)
    fixed = np.vstack([np.zeros((6, 3)), skew(r_bar + b)])
    np.testing.assert_allclose(S, fixed, atol=0.02 * np.abs(fixed).max())
    Pc = kf_chain_consider_covariance(S, np.outer(delta, delta))
    np.testing.assert_allclose(Pc, np.outer(e, e), atol=5e-3 * np.abs(np.outer(e, e)).max())


def _run_with_injected_map_error(scn, truth, frames, eta):
    """Back end over ``frames``; just before the reframe at 10 s the averaged coordinates of
    points 2-6 are moved by eta {id: (3,)} [m] on the frame that triggers it.  Returns
    ({t: KF x}, {t: KF chain sensitivity S}, frame Σf,1)."""
    be = build_back_end(scn, truth, frames, "synthetic")
    poses = chaser_poses(truth)
    xs, Ss = {}, {}
    for k, f in enumerate(frames):
        if abs(f.t - 10.0) < 1e-9:        # the first frame without point 1
            for i, d in eta.items():
                be.tracker.points[i].mean = be.tracker.points[i].mean + d
        be.step(f, poses[k])
        xs[round(f.t, 1)], Ss[round(f.t, 1)] = be.kf.x.copy(), be._kf_S.copy()
    return xs, Ss, be.tracker.frames[1]


@pytest.mark.parametrize("remap", [True, False])
def test_kf_error_from_a_frozen_frame_pose_is_its_consider_sensitivity(paper, paper_truth,
                                                                       remap):
    """Noise-free frames, the paper's frame loss at 10 s; the averaged coordinates of points
    2-6 are displaced by ~1 mm just before it, so Σf,1 is frozen with a rotation error δ and
    an origin error η_o, and points 5-6 are off too.  The KF estimate then differs from the
    undisturbed run's by S (δ, η_o) (BackEnd._kf_S, kf_chain_residual_jacobian) when the map
    restarts at the reframe (remap_after_reframe, the default).  Without the restart the
    averages mix both frames and the first-order model misses (notes §12)."""
    # the KF starts at the truth: with the paper's 0.3 m start the gain's O(δ) change acting
    # on the start-up residual is as large as S φ itself
    scn = paper.with_overrides(**{"estimation.remap_after_reframe": remap,
                                  "estimation.kf.position_err0_mm": [0.0, 0.0, 0.0],
                                  "estimation.kf.velocity_err0_mm_s": [0.0, 0.0, 0.0],
                                  "estimation.kf.b0_mm": list(paper.target.com_offset_b_mm)})
    frames = paper_frames(scn, paper_truth, np.random.default_rng(0), t_end=40.0,
                          sigma_px=0.0)
    rng = np.random.default_rng(5)
    eta = {i: rng.normal(0.0, 1e-3, 3) for i in (2, 3, 4, 5, 6)}
    x0, _, f0 = _run_with_injected_map_error(scn, paper_truth, frames, {})
    x1, S1, f1 = _run_with_injected_map_error(scn, paper_truth, frames, eta)
    dR = f0.R_featk_from_feat0.T @ f1.R_featk_from_feat0        # exp([δ×]) = R_trueᵀ R_meas
    delta = Rotation.from_matrix(dR).as_rotvec()
    eta_o = f1.origin_feat0 - f0.origin_feat0
    np.testing.assert_allclose(eta_o, eta[4], atol=1e-12)        # point 4 is Σf,1's origin
    phi = np.r_[delta, eta_o]
    misses = []
    for t in (15.0, 25.0, 40.0):
        dx = x1[t] - x0[t]
        misses.append(np.abs(dx - S1[t] @ phi).max() / np.abs(dx).max())
    if remap:
        # 5 % at 12 s: the restarted averages still hold 1/n of the old mean (the seed)
        assert max(misses) < 0.03         # 1 % here: second order in φ
    else:
        assert max(misses) > 0.1


def test_kf_process_noise_of_the_propagated_mode_is_its_own_key(paper, paper_truth):
    """estimation.kf.Q_diag_propagated replaces Q1 in synthetic mode with propagated noise
    only; paper noise keeps the paper's Q1, and rendered mode keeps Q_diag (notes §12)."""
    frames = paper_frames(paper, paper_truth, np.random.default_rng(1), t_end=0.5)
    scn = paper.with_overrides(**{"estimation.kf.Q_diag_propagated": 2e-10})
    prop = scn.with_overrides(**{"estimation.measurement_noise": "propagated"})

    def q(s, mode, truth):
        return build_back_end(s, truth, frames, mode).kf_filter.Q_proc[0, 0]
    assert q(prop, "synthetic", paper_truth) == 2e-10
    assert q(scn, "synthetic", paper_truth) == paper.estimation.kf.Q_diag == 1e-8
    assert q(scn, "rendered", None) == 1e-8                   # rendered: propagated, Q_diag
    unset = prop.with_overrides(**{"estimation.kf.Q_diag_propagated": None})
    assert q(unset, "synthetic", paper_truth) == 1e-8


@pytest.mark.parametrize("h_attitude", ["measured", "predicted"])
def test_kf_gain_takes_the_rotational_prediction(paper, paper_truth, h_attitude):
    """Propagated mode.  The innovation always uses this frame's measured attitude (eq. 17).
    'measured': so does the gain.  'predicted': the gain uses the UKF's prediction at t,
    closer to the true C than one frame's TRIAD (0.7° against 1.4° mean over 3-6 s here, the
    inertia ratios still converging) and, what removes the errors-in-variables bias on b,
    uncorrelated with that frame's attitude error."""
    scn = paper.with_overrides(**{"estimation.measurement_noise": "propagated",
                                  "estimation.kf.h_attitude": h_attitude})
    frames = paper_frames(scn, paper_truth, np.random.default_rng(2), t_end=6.0)
    be = build_back_end(scn, paper_truth, frames, "synthetic")
    assert isinstance(be, BackEnd) and be.cfg.kf_h_attitude == h_attitude
    R_fb, _ = true_feature_frame(scn, (1, 2, 3))
    used_C, meas_C = [], []
    orig_update = TranslationalKF.update
    orig_process = be.tracker.process

    def update(self, s, z, C, R=None, R_lvlh_from_tgt_gain=None):
        used_C.append((C, R_lvlh_from_tgt_gain))
        return orig_update(self, s, z, C, R, R_lvlh_from_tgt_gain)

    def process(frame, **kw):
        m = orig_process(frame, **kw)
        meas_C.append(None if m is None else m.R("triad"))
        return m
    be.tracker.process = process
    TranslationalKF.update = update
    try:
        for f, c in zip(frames, chaser_poses(paper_truth)):
            be.step(f, c)
    finally:
        TranslationalKF.update = orig_update
    R_lvlh_from_cam = be.cfg.rig.R_cam_from_chs.T        # chaser held on its LVLH frame
    err_H, err_meas = [], []
    for k, ((C_inn, C_gain), R_meas) in enumerate(zip(used_C, meas_C)):
        C_true = R_lvlh_from_cam @ paper_truth.R_cam_from_body[k] @ R_fb.T
        C_meas = R_lvlh_from_cam @ R_meas
        np.testing.assert_array_equal(C_inn, C_meas)          # the innovation: eq. (17)
        if k == 0 or h_attitude == "measured":
            assert C_gain is None                               # gain from the same C
        if frames[k].t >= 3.0 and h_attitude == "predicted":
            err_H.append(_rotvec(C_true.T @ C_gain))
            err_meas.append(_rotvec(C_true.T @ C_meas))
    if h_attitude == "predicted":
        err_H, err_meas = np.array(err_H), np.array(err_meas)      # (K, 3) [rad]
        assert np.mean(np.linalg.norm(err_H, axis=1)) < 0.7 * np.mean(
            np.linalg.norm(err_meas, axis=1))
        # uncorrelated with this frame's measurement error (pooled over the axes)
        a, m = (err_H - err_H.mean(0)).ravel(), (err_meas - err_meas.mean(0)).ravel()
        assert abs(a @ m) / np.sqrt((a @ a) * (m @ m)) < 0.35


def _rotvec(R):
    return Rotation.from_matrix(R).as_rotvec()
