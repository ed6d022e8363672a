"""Translational KF: CW dynamics vs the CW closed form, eq. (21), convergence and NIS."""

import numpy as np
from scipy.linalg import expm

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


def test_kf_estimates_mass_centre_offset_of_a_tumbling_target():
    rng = np.random.default_rng(11)
    dt, T = 0.1, 120.0
    kf = TranslationalKF(N_RAD_S, 1e-10 * np.eye(9), 4e-4 * np.eye(3))
    x_true = np.r_[0.0, -9.94, 0.0, 0.0, 0.0, 0.0, -0.1, 0.2, -0.3]
    s = KFState(t=0.0, x=x_true + np.r_[[0.3] * 3, [0.05] * 3, 0.1, -0.2, 0.3],
                P=np.diag([0.1] * 3 + [0.01] * 3 + [0.1] * 3))
    w1, w2 = np.array([0.3, 0.5, 0.8]), np.array([0.6, -0.1, 0.2])
    Phi_true = cw_closed_form(N_RAD_S, dt)
    nis = []
    for k in range(int(T / dt)):
        t = (k + 1) * dt
        x_true[:6] = Phi_true @ x_true[:6]
        th = 0.11 * t
        from scipy.spatial.transform import Rotation
        C = (Rotation.from_rotvec(w1 / np.linalg.norm(w1) * th)
             * Rotation.from_rotvec(w2 * np.sin(0.05 * t))).as_matrix()
        z = measurement_matrix(C) @ x_true + rng.normal(0.0, 0.02, 3)
        s = kf.predict(s, dt)
        s, inn = kf.update(s, z, C)
        nis.append(inn.nis)
    err_mm = 1e3 * np.abs(s.x - x_true)
    assert err_mm[6:].max() < 10.0                          # b [mm]
    assert err_mm[:3].max() < 10.0                          # ρ [mm]
    assert 2.7 < np.mean(nis[200:]) < 3.3                   # χ²(3) mean, 1000 samples
