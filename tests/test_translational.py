"""Translational KF: CW dynamics vs the CW closed form, eq. (21), convergence and NIS."""

import numpy as np
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from estimators.translational import (KFState, TranslationalKF, cw_closed_form, cw_matrix,
                                      measurement_matrix)

N_RAD_S = np.sqrt(3.986004418e14 / 6.7e6**3)          # paper's 6700 km orbit


def test_cw_matrix_exponential_equals_closed_form():
    """Curtis, Orbital Mechanics for Engineering Students, eq. 7.53 (x radial, y along)."""
    for t in (0.1, 60.0, 1000.0):
        Phi = expm(cw_matrix(N_RAD_S)[:6, :6] * t)
        np.testing.assert_allclose(Phi, cw_closed_form(N_RAD_S, t), atol=1e-9)


def test_eq21_first_order_transition_error_is_second_order():
    kf = TranslationalKF(N_RAD_S, 1e-8 * np.eye(9), 4e-4 * np.eye(3))
    Phi, Q = kf.discretise(0.1)
    err = np.abs(Phi[:6, :6] - cw_closed_form(N_RAD_S, 0.1)).max()
    assert err < 2 * N_RAD_S * 0.1**2                   # O(n T²): the Coriolis term T²n
    np.testing.assert_allclose(Q, Q.T, atol=0)
    np.linalg.cholesky(Q)


def test_cw_free_drift_matches_paper_truth(paper_truth):
    """The chaser 9.94 m behind on the same circular orbit: CW propagation of the truth's
    first state stays on the two-body truth within 0.1 mm over 300 s."""
    tr = paper_truth
    x0 = np.r_[tr.rho_lvlh[0], tr.rhodot_lvlh[0]]
    x300 = cw_closed_form(N_RAD_S, tr.t[-1] - tr.t[0]) @ x0
    assert np.abs(x300[:3] - tr.rho_lvlh[-1]).max() < 1e-4


def _tumbling_C(t: float) -> np.ndarray:
    """C_t^o of a target spinning at 0.11 rad/s with a slow nutation."""
    w1, w2 = np.array([0.3, 0.5, 0.8]), np.array([0.6, -0.1, 0.2])
    return (Rotation.from_rotvec(w1 / np.linalg.norm(w1) * 0.11 * t)
            * Rotation.from_rotvec(w2 * np.sin(0.05 * t))).as_matrix()


def test_kf_estimates_mass_centre_offset_of_a_tumbling_target():
    rng = np.random.default_rng(11)
    dt, T = 0.1, 120.0
    kf = TranslationalKF(N_RAD_S, 1e-10 * np.eye(9), 4e-4 * np.eye(3))
    x_true = np.r_[0.0, -9.94, 0.0, 0.0, 0.0, 0.0, -0.1, 0.2, -0.3]
    s = KFState(t=0.0, x=x_true + np.r_[[0.3] * 3, [0.05] * 3, 0.1, -0.2, 0.3],
                P=np.diag([0.1] * 3 + [0.01] * 3 + [0.1] * 3))
    Phi_true = cw_closed_form(N_RAD_S, dt)
    nis = []
    for k in range(int(T / dt)):
        t = (k + 1) * dt
        x_true[:6] = Phi_true @ x_true[:6]
        C = _tumbling_C(t)
        z = measurement_matrix(C) @ x_true + rng.normal(0.0, 0.02, 3)
        s = kf.predict(s, dt)
        s, inn = kf.update(s, z, C)
        nis.append(inn.nis)
    err_mm = 1e3 * np.abs(s.x - x_true)
    assert err_mm[6:].max() < 10.0                          # b [mm]
    assert err_mm[:3].max() < 10.0                          # ρ [mm]
    assert 2.7 < np.mean(nis[200:]) < 3.3                   # χ²(3) mean, 1000 samples


def test_measurement_bias_states_leave_the_filter_alone_when_zero_and_stay_stationary():
    """σ = 0: no bias states, the plain filter.  σ > 0: a tiny σ gives the plain filter's
    update to first order, and prediction alone keeps the bias at its stationary σ² I with
    the exact Gauss–Markov decay exp(−T/τ) of the estimate and the cross-covariance."""
    plain = TranslationalKF(N_RAD_S, 1e-8 * np.eye(9), 1e-4 * np.eye(3))
    assert plain.start(0.0, np.zeros(9), np.eye(9)).beta is None
    tiny = TranslationalKF(N_RAD_S, 1e-8 * np.eye(9), 1e-4 * np.eye(3),
                           bias_sigma_m=1e-9, bias_tau_s=5.0)
    x0, P0 = np.r_[0.0, -9.9, 0.0, 0, 0, 0, 0.1, 0.2, 0.3], 1e-2 * np.eye(9)
    a, b = plain.start(0.0, x0, P0), tiny.start(0.0, x0, P0)
    z = np.array([0.05, -9.7, 0.1])
    for k in range(20):
        C = _tumbling_C(0.1 * (k + 1))
        a, _ = plain.update(plain.predict(a, 0.1), z, C)
        b, _ = tiny.update(tiny.predict(b, 0.1), z, C)
    np.testing.assert_allclose(b.x, a.x, atol=1e-9)
    np.testing.assert_allclose(b.P, a.P, atol=1e-12)
    gm = TranslationalKF(N_RAD_S, 1e-8 * np.eye(9), 1e-4 * np.eye(3),
                         bias_sigma_m=0.005, bias_tau_s=5.0)
    s = gm.start(0.0, x0, P0)
    s, _ = gm.update(s, z, _tumbling_C(0.0))
    s1 = gm.predict(s, 0.1)
    f = np.exp(-0.1 / 5.0)
    np.testing.assert_allclose(s1.beta, f * s.beta, rtol=1e-12)
    np.testing.assert_allclose(s1.P_xbeta, f * gm.discretise(0.1)[0] @ s.P_xbeta, rtol=1e-12)
    for _ in range(2000):                                    # 200 s = 40 τ
        s1 = gm.predict(s1, 0.1)
    np.testing.assert_allclose(s1.P_beta, 0.005**2 * np.eye(3), rtol=1e-6)


def test_measurement_bias_states_make_rho_consistent_under_a_slowly_varying_error():
    """z = H x + β + ε with β a Gauss–Markov process (σ 5 mm, τ 5 s) and white ε of 2 mm:
    the filter that carries β reports ρ's covariance right (mean NEES, 3 dof, over 20 runs
    inside the χ² band), the filter that takes the error for white claims far too much."""
    from scipy.stats import chi2
    dt, n_steps, n_runs, sig, tau = 0.1, 600, 20, 0.005, 5.0
    f = np.exp(-dt / tau)
    Phi_true = cw_closed_form(N_RAD_S, dt)
    R = 0.002**2 * np.eye(3)
    nees = {0.0: [], sig: []}
    for run in range(n_runs):
        rng = np.random.default_rng(100 + run)
        x_true = np.r_[0.0, -9.94, 0.0, 0.0, 0.0, 0.0, -0.1, 0.2, -0.3]
        P0 = np.diag([0.1] * 3 + [0.01] * 3 + [0.1] * 3)
        x0 = x_true + rng.multivariate_normal(np.zeros(9), P0)
        beta = rng.normal(0.0, sig, 3)
        filters = {s: TranslationalKF(N_RAD_S, 1e-10 * np.eye(9), R, bias_sigma_m=s,
                                      bias_tau_s=tau) for s in nees}
        states = {s: filters[s].start(0.0, x0.copy(), P0) for s in nees}
        for k in range(n_steps):
            t = (k + 1) * dt
            x_true[:6] = Phi_true @ x_true[:6]
            beta = f * beta + rng.normal(0.0, sig * np.sqrt(1 - f * f), 3)
            C = _tumbling_C(t)
            z = measurement_matrix(C) @ x_true + beta + rng.multivariate_normal(np.zeros(3), R)
            for s, kf in filters.items():
                st, _ = kf.update(kf.predict(states[s], dt), z, C)
                states[s] = st
        for s, st in states.items():
            e = st.x[:3] - x_true[:3]
            nees[s].append(e @ np.linalg.solve(st.P[:3, :3], e))
    lo, hi = chi2.ppf([0.005, 0.995], 3 * n_runs) / n_runs
    assert lo < np.mean(nees[sig]) < hi, nees[sig]
    assert np.mean(nees[0.0]) > 5 * hi, nees[0.0]


def test_filter_records_is_predict_and_update_in_turn():
    """The re-filter's one loop (``filter_records``) gives the state of ``predict`` and
    ``update`` record by record — with a separate gain attitude, uneven steps, the record
    at the start time (no predict) and the bias states — to rounding."""
    rng = np.random.default_rng(3)
    t = np.r_[0.0, np.cumsum(rng.choice([0.1, 0.2, 0.3], 40))]
    C = np.array([_tumbling_C(tk) for tk in t])
    C_gain = np.array([Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ c
                       for c in C])
    z = np.array([0.05, -9.7, 0.1]) + rng.normal(0.0, 0.01, (len(t), 3))
    R = np.array([np.diag(rng.uniform(1e-5, 1e-4, 3)) for _ in t])
    x0, P0 = np.r_[0.0, -9.9, 0.0, 0, 0, 0, 0.1, 0.2, 0.3], 1e-2 * np.eye(9)
    for sigma in (0.0, 0.004):
        kf = TranslationalKF(N_RAD_S, 1e-8 * np.eye(9), 1e-4 * np.eye(3),
                             bias_sigma_m=sigma, bias_tau_s=20.0)
        s = kf.start(t[0], x0, P0)
        for k in range(len(t)):
            if t[k] > s.t:
                s = kf.predict(s, t[k] - s.t)
            s = kf.update(s, z[k], C[k], R[k], R_lvlh_from_tgt_gain=C_gain[k])[0]
        f = kf.filter_records(kf.start(t[0], x0, P0), t, z, C, R, C_gain)
        assert f.t == s.t
        np.testing.assert_allclose(f.x, s.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(f.P, s.P, rtol=0, atol=1e-15)
        if sigma:
            np.testing.assert_allclose(f.beta, s.beta, rtol=0, atol=1e-12)
            np.testing.assert_allclose(f.P_xbeta, s.P_xbeta, rtol=0, atol=1e-15)
            np.testing.assert_allclose(f.P_beta, s.P_beta, rtol=0, atol=1e-15)
        else:
            assert f.beta is None


def test_bench_refilter_times_two_ways_that_agree():
    """``satpose bench``'s re-filter stage: the batched fits and filter give the record-by-
    record ones (the fits exactly, the final state to rounding), and both take time."""
    from pipeline.bench import bench_refilter
    r = bench_refilter(n_records=60, per_record=6)
    assert r["records"] == 60
    assert r["fits_max_diff"] == 0.0
    assert r["kf_max_state_diff"] < 1e-12
    assert min(r["fits_batch_s"], r["fits_one_by_one_s"], r["kf_batch_s"],
               r["kf_one_by_one_s"]) > 0.0
