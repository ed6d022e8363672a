"""Rotational model, Jacobian (eqs. 39-40) and the shared EKF/UKF interface."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from estimators.covariance import CovarianceError
from estimators import rotational as rot

OMEGA_RAD_S = np.deg2rad([2.5, 5.0, 3.0])
RATIOS_FEAT0 = np.array([10 / 12, 13 / 12, 2.5 / 12, -1.5 / 12, -3.0 / 12])  # eq. 51 in feat0


def nominal(seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rot.qexp(rng.normal(size=3)), OMEGA_RAD_S, RATIOS_FEAT0])


def test_jacobian_blocks_match_finite_differences_of_euler_equations():
    x = nominal()
    A = rot.error_jacobian(x)
    eps = 1e-7
    for j in range(3, 11):                         # δω and δI columns of the ω̇ rows
        e = np.zeros(11)
        e[j] = eps
        fd = (rot.state_derivative(rot.state_add(x, e))[4:7]
              - rot.state_derivative(rot.state_add(x, -e))[4:7]) / (2 * eps)
        np.testing.assert_allclose(A[3:6, j], fd, atol=1e-9)


def test_transition_matrix_matches_finite_differences_of_rk4_map():
    x = nominal(1)
    dt = 0.1
    x1, Phi = rot.fx_and_phi(x, dt, 2)
    eps = 1e-6
    fd = np.zeros((11, 11))
    for j in range(11):
        e = np.zeros(11)
        e[j] = eps
        fd[:, j] = (rot.state_residual(rot.fx(rot.state_add(x, e), dt, 2), x1)
                    - rot.state_residual(rot.fx(rot.state_add(x, -e), dt, 2), x1)) / (2 * eps)
    np.testing.assert_allclose(Phi, fd, atol=1e-8)
    # the filter's Φ: exp(A(ω̄) dt) at the midpoint rate, O(dt³) (measured 2e-7)
    x1f, Phi_fast = rot.fx_and_phi_fast(x, dt, 2)
    np.testing.assert_allclose(x1f, x1, atol=1e-15)
    np.testing.assert_allclose(Phi_fast, fd, atol=1e-6)
    # the paper's first-order Φ = I + A T (eq. 38) is close but not exact
    assert np.abs(Phi - np.eye(11) - rot.error_jacobian(x) * dt).max() < 1e-2


def test_rk4_conserves_angular_momentum_magnitude_and_energy():
    x = nominal(2)
    I = rot.inertia_matrix(x[7:12])
    h0, e0 = np.linalg.norm(I @ x[4:7]), x[4:7] @ I @ x[4:7]
    for _ in range(3000):
        x = rot.fx(x, 0.1, 2)
    w = x[4:7]
    assert abs(np.linalg.norm(I @ w) / h0 - 1) < 1e-9
    assert abs((w @ I @ w) / e0 - 1) < 1e-9


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_state_add_residual_round_trip(seed):
    rng = np.random.default_rng(seed)
    x = nominal(seed)
    dx = rng.normal(size=11) * np.r_[[0.5] * 3, [0.1] * 3, [0.2] * 5]
    np.testing.assert_allclose(rot.state_residual(rot.state_add(x, dx), x), dx, atol=1e-12)


def _run(filt, seed, T=40.0, dt=0.1, sigma_rad=np.deg2rad(0.5)):
    """Track a simulated tumble (same model, true ratios) from the paper's initial errors."""
    rng = np.random.default_rng(seed)
    x_true = nominal(seed)
    x0 = rot.state_add(x_true, np.r_[np.deg2rad([1, 2, -1]), np.deg2rad([0.5, 0.3, -0.5]),
                                     [1, 1, 0, 0, 0] - RATIOS_FEAT0])
    P0 = np.diag([3.2e-4] * 3 + [8e-5] * 3 + [4e-2] * 5)
    s = rot.RotState(t=0.0, x=x0, P=P0)
    nis = []
    for k in range(int(T / dt)):
        x_true = rot.fx(x_true, dt, 8)
        s = filt.predict(s, dt)
        q_meas = rot.qmul(x_true[:4], rot.qexp(sigma_rad * rng.normal(size=3)))
        s, inn = filt.update(s, q_meas)
        nis.append(inn.nis)
        np.linalg.cholesky(s.P)                       # stays PD
        np.testing.assert_allclose(s.P, s.P.T, rtol=0, atol=1e-18)
    return s, x_true, np.array(nis)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_filters_converge_with_consistent_nis(kind):
    R = np.deg2rad(0.5)**2 * np.eye(3)
    Q = np.diag([1e-12] * 11)
    filt = (rot.RotationalEKF(Q, R) if kind == "ekf"
            else rot.RotationalUKF(Q, R, alpha=0.005, beta=3.0, kappa=0.0))
    s, x_true, nis = _run(filt, seed=4)
    err = rot.state_residual(x_true, s.x)
    assert np.rad2deg(np.abs(err[0:3])).max() < 0.5          # attitude [deg]
    assert np.rad2deg(np.abs(err[3:6])).max() < 0.1          # rate [deg/s]
    assert np.abs(err[6:]).max() < 0.1                       # inertia ratios
    # Consistency with its own P: the UKF stays within 4σ; the EKF, linearised about an
    # inertia estimate still ~0.1 off, is overconfident at 40 s (seen: 3.3σ in attitude,
    # 4.1σ in rate with this seed) — a measured EKF/UKF difference, not a tuning.
    n_sigma = 4.0 if kind == "ukf" else 6.0
    assert np.all(np.abs(err) < n_sigma * np.sqrt(np.diag(s.P)))
    # mean NIS of 3-dof innovations after the transient: 95 % band for 300 samples
    assert 2.6 < nis[100:].mean() < 3.45


def test_filters_share_one_interface_and_agree_on_first_step():
    R = np.deg2rad(0.5)**2 * np.eye(3)
    Q = 1e-12 * np.eye(11)
    s0 = rot.RotState(t=0.0, x=nominal(5), P=np.diag([3.2e-4] * 3 + [8e-5] * 3 + [4e-2] * 5))
    q_meas = rot.qmul(nominal(5)[:4], rot.qexp(np.deg2rad([0.3, -0.2, 0.1])))
    out = []
    for f in (rot.RotationalEKF(Q, R), rot.RotationalUKF(Q, R)):
        s1 = f.predict(s0, 0.1)
        s2, inn = f.update(s1, q_meas)
        assert s2 is not s1 and s0.t == 0.0 and s2.t == pytest.approx(0.1)
        out.append((s2.x, inn.nis))
    # same linear measurement; they differ only by the UKF's second-order prediction terms
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-4)
    assert abs(out[0][1] - out[1][1]) < 0.05 * out[0][1]


def test_non_pd_covariance_names_the_step():
    f = rot.RotationalEKF(1e-12 * np.eye(11), 1e-4 * np.eye(3))
    bad = rot.RotState(t=12.3, x=nominal(), P=-np.eye(11))
    with pytest.raises(CovarianceError, match=r"ekf predict t=12\.400s"):
        f.predict(bad, 0.1)
    g = rot.RotationalUKF(1e-12 * np.eye(11), 1e-4 * np.eye(3))
    with pytest.raises(CovarianceError, match=r"ukf predict t=12\.400s"):
        g.predict(bad, 0.1)


def test_inertia_process_noise_is_the_one_step_effect_of_the_inertia_error():
    """G δI of inertia_process_noise matches the RK4 map's response to an inertia error
    over one 0.1 s step: δω to 1 % and δθ to 5 % of their size (first order in dt)."""
    x = nominal(3)
    dt = 0.1
    base = rot.fx(x, dt)
    rng = np.random.default_rng(5)
    P_II = np.diag(rng.uniform(1e-4, 4e-2, 5))
    Q = rot.inertia_process_noise(x, P_II, dt)
    assert np.abs(Q[6:, :]).max() == 0.0 and np.abs(Q[:, 6:]).max() == 0.0
    assert np.allclose(Q, Q.T, atol=1e-30) and np.linalg.eigvalsh(Q).min() > -1e-12 * np.abs(Q).max()
    for j in range(5):
        dI = np.zeros(5)
        dI[j] = 1e-6
        xp = x.copy()
        xp[7:12] += dI
        d = rot.state_residual(rot.fx(xp, dt), base)[0:6]          # (δθ, δω) after dt
        Qj = rot.inertia_process_noise(x, np.outer(dI, dI), dt)[0:6, 0:6]
        # diag of G δI δIᵀ Gᵀ = (G δI)²: compare magnitudes per component
        assert np.allclose(np.abs(d[3:6]), np.sqrt(np.diag(Qj))[3:6], rtol=1e-2, atol=1e-12)
        assert np.allclose(np.abs(d[0:3]), np.sqrt(np.diag(Qj))[0:3], rtol=5e-2, atol=1e-13)
    P0 = np.zeros((5, 5))
    assert np.abs(rot.inertia_process_noise(x, P0, dt)).max() == 0.0
