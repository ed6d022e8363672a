"""Translational Kalman filter (paper section 4): relative position, velocity, mass centre.

State (eq. 19), x (9,) = [ρ, ρ̇, b]:
    ρ (3) [m] — target CoM -> chaser CoM, in the target LVLH frame Σo' (x radial out,
          y along-track, z orbit normal); ρ̇ (3) [m/s] its rate in that frame;
    b (3) [m] — o_t -> o_r, the offset of the assumed mass centre from the true one,
          in tgt axes (∥ feat0), constant (eq. 18).
Dynamics: Clohessy-Wiltshire (eqs. 12, 20) with K(n) = diag(3n², 0, −n²) and −2[n×] ρ̇.
(The paper's printed K(n) reads diag(−3n², 0, n²), which contradicts its own −2[n×] term
and the CW equations of its x-radial frame; the signs here are the CW ones, pinned by a test
against the CW closed form.)  Discretisation per eq. (21): Φ = I + A T and
Q₁ₖ = T (I + A T/2) ηηᵀ (I + A T/2)ᵀ T, with the paper's Q1 = 1e-8 I9 standing for ηηᵀ
(eq. 21 writes Q₁ₖ in terms of ηηᵀ; at T = 0.1 s that is 1e-10 per step).  Taking Q1 as
the per-step matrix instead lets ρ̇ random-walk by ~5 mm/s over 300 s, which soaks up the
slow signal that separates b from ρ (final mass-centre error 30/34/48 mm instead of
10/10/15 mm on the paper scenario, seed 2014).
Measurement (eq. 17): z = mean_i(C_t^o r_i − ρ_i) = ρ − C_t^o b + ε, H = [I, 0, −C_t^o].
Measurement bias (optional, rendered mode): z = H x + β + ε with β (3,) [m, LVLH] a
first-order Gauss–Markov process, β_{k+1} = f β_k + u_k, f = exp(−T/τ), Var u_k = (1 − f²) σ²
(stationary variance σ², correlation time τ).  The filter then carries β as three more states
(kept in KFState.beta / P_xbeta / P_beta, so x and P stay the nine states of eq. 19): the
rendered front end's z has a slowly varying error of a few millimetres (the map's generations
disagree as the view changes, docs/estimation-notes.md §24) that, taken for white noise, the
CW dynamics turn into ρ̇ and an overconfident ρ.
NEES against truth (evaluator): e = x_true − x̂ with b_true = target.com_offset_b in tgt
axes; NEES = eᵀ P⁻¹ e (χ², 9 dof), P = covariances.npz["P_kf"].
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from estimators.covariance import Innovation, check_pd, linear_update


def cw_matrix(n: float) -> np.ndarray:
    """A₁ (9, 9) of eq. (20) for mean motion n [rad/s]."""
    A = np.zeros((9, 9))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 0:3] = np.diag([3.0 * n**2, 0.0, -n**2])                    # K(n)
    A[3:6, 3:6] = -2.0 * np.array([[0.0, -n, 0.0], [n, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return A


def cw_closed_form(n: float, t: float) -> np.ndarray:
    """Exact CW state transition (6, 6) for [ρ, ρ̇] over t [s] (e.g. Curtis, eq. 7.53)."""
    s, c = np.sin(n * t), np.cos(n * t)
    return np.array([
        [4 - 3 * c, 0, 0, s / n, 2 * (1 - c) / n, 0],
        [6 * (s - n * t), 1, 0, 2 * (c - 1) / n, (4 * s - 3 * n * t) / n, 0],
        [0, 0, c, 0, 0, s / n],
        [3 * n * s, 0, 0, c, 2 * s, 0],
        [6 * n * (c - 1), 0, 0, -2 * s, 4 * c - 3, 0],
        [0, 0, -n * s, 0, 0, c]])


def measurement_matrix(R_lvlh_from_tgt: np.ndarray) -> np.ndarray:
    """H₁ (3, 9) = [I, 0, −C_t^o] of eq. (17)."""
    return np.hstack([np.eye(3), np.zeros((3, 3)), -R_lvlh_from_tgt])


@dataclass(frozen=True)
class KFState:
    """x (9,) = [ρ, ρ̇, b] (module docstring); P (9, 9); t [s].

    With a measurement bias (module docstring): beta (3,) [m] its estimate, P_xbeta (9, 3)
    its cross-covariance with x, P_beta (3, 3) its covariance; all None without one."""

    t: float
    x: np.ndarray
    P: np.ndarray
    beta: np.ndarray | None = None
    P_xbeta: np.ndarray | None = None
    P_beta: np.ndarray | None = None


class TranslationalKF:
    """Linear KF of section 4.3.  ``predict``/``update`` return new states.

    n : orbit mean motion [rad/s]; Q_proc : (9, 9) ηηᵀ of eq. (21) (the paper's Q1);
    R_meas : (3, 3) R1 [m²]; bias_sigma_m [m], bias_tau_s [s] : the measurement bias's
    stationary σ and correlation time (module docstring); σ = 0: no bias states.
    """

    name = "kf"

    def __init__(self, n: float, Q_proc: np.ndarray, R_meas: np.ndarray,
                 bias_sigma_m: float = 0.0, bias_tau_s: float = np.inf):
        if bias_sigma_m < 0.0 or not bias_tau_s > 0.0:
            raise ValueError(f"measurement bias needs σ ≥ 0 and τ > 0, got σ = "
                             f"{bias_sigma_m} m, τ = {bias_tau_s} s")
        self.n = float(n)
        self.A = cw_matrix(self.n)
        self.Q_proc = np.asarray(Q_proc, float)
        self.R_meas = np.asarray(R_meas, float)
        self.bias_sigma_m = float(bias_sigma_m)
        self.bias_tau_s = float(bias_tau_s)
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def start(self, t: float, x: np.ndarray, P: np.ndarray) -> KFState:
        """The state at t from x (9,), P (9, 9); the bias, if carried, starts at its
        stationary distribution (mean 0, σ² I), uncorrelated with x."""
        if self.bias_sigma_m == 0.0:
            return KFState(t=t, x=x, P=P)
        return KFState(t=t, x=x, P=P, beta=np.zeros(3), P_xbeta=np.zeros((9, 3)),
                       P_beta=self.bias_sigma_m**2 * np.eye(3))

    def discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Φ₁ and Q₁ₖ of eq. (21) for step dt [s]."""
        if dt not in self._cache:
            Phi = np.eye(9) + self.A * dt
            G = np.eye(9) + self.A * (dt / 2.0)
            Q = dt * G @ self.Q_proc @ G.T * dt                            # eq. (21)
            self._cache[dt] = (Phi, 0.5 * (Q + Q.T))        # exactly symmetric (BLAS order)
        return self._cache[dt]

    def _bias_step(self, dt: float) -> tuple[float, float]:
        """The bias's Gauss–Markov step over dt [s], exact: β ← f β, σ² added (1 − f²) σ_b²."""
        f = np.exp(-dt / self.bias_tau_s)
        return f, (1.0 - f * f) * self.bias_sigma_m**2

    @staticmethod
    def _stacked(s: KFState) -> tuple[np.ndarray, np.ndarray]:
        """The state [x, β] (12,) and its covariance (12, 12) of a state carrying the bias."""
        return (np.concatenate([s.x, s.beta]),
                np.block([[s.P, s.P_xbeta], [s.P_xbeta.T, s.P_beta]]))

    def predict(self, s: KFState, dt: float) -> KFState:
        Phi, Q = self.discretise(dt)                                        # eq. (24)
        P = check_pd(Phi @ s.P @ Phi.T + Q, f"kf predict t={s.t + dt:.3f}s")
        if s.beta is None:
            return KFState(t=s.t + dt, x=Phi @ s.x, P=P)
        f, q = self._bias_step(dt)
        P_beta = f * f * s.P_beta + q * np.eye(3)
        return KFState(t=s.t + dt, x=Phi @ s.x, P=P, beta=f * s.beta,
                       P_xbeta=f * Phi @ s.P_xbeta, P_beta=P_beta)

    def filter_records(self, s: KFState, t: np.ndarray, z: np.ndarray, C: np.ndarray,
                       R_meas: np.ndarray, C_gain: np.ndarray) -> KFState:
        """The state after ``predict`` to each t[k] and ``update`` with z[k], C[k],
        R_meas[k], C_gain[k] in turn (t (K,) [s], z (K, 3), the others (K, 3, 3)), from s:
        the arithmetic of the two methods on the stacked state [x, β], without their
        per-step objects and PD checks (``BackEnd._refilter_kf`` runs the whole history
        again at every map adjustment); P is checked once, at the end.  No predict where
        t[k] equals the time reached."""
        nb = 0 if s.beta is None else 3
        x, P = (s.x, s.P) if s.beta is None else self._stacked(s)
        I, n = np.eye(9 + nb), 9 + nb
        Phi_a, Q_a = np.eye(n), np.zeros((n, n))
        H, Hg = np.zeros((3, n)), np.zeros((3, n))
        H[:, 0:3] = Hg[:, 0:3] = np.eye(3)
        if nb:
            H[:, 9:] = Hg[:, 9:] = np.eye(3)
        t_now = s.t
        for k in range(len(t)):
            dt = float(t[k] - t_now)
            if dt != 0.0:                                                    # eq. (24)
                Phi_a[:9, :9], Q_a[:9, :9] = self.discretise(dt)
                if nb:
                    f, q = self._bias_step(dt)
                    Phi_a[9:, 9:] = f * np.eye(3)
                    Q_a[9:, 9:] = q * np.eye(3)
                x = Phi_a @ x
                P = Phi_a @ P @ Phi_a.T + Q_a
                P = 0.5 * (P + P.T)
                t_now = float(t[k])
            H[:, 6:9], Hg[:, 6:9] = -C[k], -C_gain[k]                      # eq. (17)
            S = Hg @ P @ Hg.T + R_meas[k]
            K = np.linalg.solve(0.5 * (S + S.T), Hg @ P).T                  # P Hᵀ S⁻¹
            x = x + K @ (z[k] - H @ x)
            IKH = I - K @ Hg                                                 # eq. (25)
            P = IKH @ P @ IKH.T + K @ R_meas[k] @ K.T
            P = 0.5 * (P + P.T)
        P = check_pd(P, f"kf re-filter to t={t_now:.3f}s")
        if not nb:
            return KFState(t=t_now, x=x, P=P)
        return KFState(t=t_now, x=x[:9], P=P[:9, :9], beta=x[9:], P_xbeta=P[:9, 9:],
                       P_beta=P[9:, 9:])

    def update(self, s: KFState, z: np.ndarray, R_lvlh_from_tgt: np.ndarray,
               R_meas: np.ndarray | None = None,
               R_lvlh_from_tgt_gain: np.ndarray | None = None) -> tuple[KFState, Innovation]:
        """Measurement update with z (3,) of eq. (17) [m] (Joseph form, eq. 25).

        R_lvlh_from_tgt : C_t^o of the innovation z − H x̂; R_lvlh_from_tgt_gain : C_t^o of
        the gain and covariance update, if another one (e.g. a predicted attitude whose error
        does not depend on this z's noise, estimators/back_end.py), else the same.
        """
        H = measurement_matrix(R_lvlh_from_tgt)
        H_gain = H if R_lvlh_from_tgt_gain is None else measurement_matrix(R_lvlh_from_tgt_gain)
        R = self.R_meas if R_meas is None else R_meas
        where = f"kf update t={s.t:.3f}s"
        if s.beta is None:
            dx, P, inn = linear_update(s.P, H_gain, R, z - H @ s.x, where)
            return KFState(t=s.t, x=s.x + dx, P=P), inn
        # the twelve states [x, β]: z = [H, I] [x; β] + ε
        _, Pa = self._stacked(s)
        dx, Pa, inn = linear_update(Pa, np.hstack([H_gain, np.eye(3)]), R,
                                    z - H @ s.x - s.beta, where)
        return KFState(t=s.t, x=s.x + dx[:9], P=Pa[:9, :9], beta=s.beta + dx[9:],
                       P_xbeta=Pa[:9, 9:], P_beta=Pa[9:, 9:]), replace(inn, K=inn.K[:9])
