"""Rotational filters (paper section 5): attitude, rate and inertia ratios of the target.

State (eq. 33), stored as a flat nominal vector ``x`` (12,):
    x[0:4]   q_eci_from_tgt — scalar-first Hamilton quaternion.  The paper's q "defines the
             rotation from inertial to the target body frame" and obeys q̇ = ½ q ⊗ [0, ω]
             (eq. 28) with ω in target axes: in Hamilton algebra that is the quaternion
             that maps tgt vectors into eci, so that is its honest name here.  Outputs give
             its conjugate q_tgt_from_eci as well.
    x[4:7]   ω_tgt — angular velocity of tgt w.r.t. eci, in tgt axes [rad/s]
    x[7:12]  inertia ratios [Iyy, Izz, Ixy, Ixz, Iyz] / Ixx in tgt (= feat0) axes (eq. 31)

Error state (eqs. 34-35), δx (11,):
    δθ (3) [rad] with q_true = q̂ ⊗ exp(δθ)  (δq = q̂⁻¹ ⊗ q, δq13 ≈ δθ/2; the paper's
           matrices on δq13 are multiplied by 4 for δθ by the caller),
    δω = ω − ω̂ (3) [rad/s],  δI = I − Î (5).
NEES against truth (evaluator): e = [attitude_error(q̂_tgt_from_eci, q_tgt_from_eci) (which
equals rotvec(q̂_eci_from_tgt⁻¹ ⊗ q_eci_from_tgt)), ω − ω̂, I − Î]; NEES = eᵀ P⁻¹ e, χ²(11).

Measurement (eqs. 26, 27, 41): a measured q_eci_from_tgt; the residual is
δθ_meas = rotvec(q̂⁻¹ ⊗ q_meas), so H = [I₃ 0 0] in the error state.

The process model (eq. 36, w = 0) is integrated with RK4 substeps; the EKF integrates its
transition matrix Φ̇ = A(x(t)) Φ alongside (A of eqs. 39-40 in δθ form) instead of the
paper's first-order Φ = I + A T (eq. 38).  The UKF (eqs. 46-50) draws sigma points on the
error state and maps them through q̂ ⊗ exp(δθ) — the quaternion is never added to and
renormalised.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from estimators.covariance import CovarianceError, Innovation, check_pd, linear_update, symmetrize
from estimators.rotations import quat_conj as qconj, quat_mul as qmul

NX = 12        # nominal state size
NE = 11        # error state size
_INERTIA_IDX = ((1, 1), (2, 2), (0, 1), (0, 2), (1, 2))   # Iyy, Izz, Ixy, Ixz, Iyz


# --- batched quaternion algebra (scalar first, Hamilton) -----------------------------------
def qexp(phi: np.ndarray) -> np.ndarray:
    """Unit quaternion (…, 4) of rotation vectors phi (…, 3) [rad]."""
    ang = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * ang
    # sin(a/2)/a, series below 1e-4 rad
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(ang < 1e-4, 0.5 - ang**2 / 48.0, np.sin(half) / np.where(ang == 0, 1, ang))
    return np.concatenate([np.cos(half), k * phi], axis=-1)


def qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (…, 3) [rad] of unit quaternions (…, 4), shortest rotation."""
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(s < 1e-9, 2.0 / q[..., :1], ang / np.where(s == 0, 1, s))
    return k * v


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """q_a_from_b (4,), w ≥ 0, of R_a_from_b (3, 3) (Shepperd's method; fast scalar path)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    k = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if k == 0:
        q = np.array([1.0 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    elif k == 1:
        q = np.array([R[2, 1] - R[1, 2], 1.0 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0],
                      R[0, 2] + R[2, 0]])
    elif k == 2:
        q = np.array([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1.0 + 2 * R[1, 1] - tr,
                      R[1, 2] + R[2, 1]])
    else:
        q = np.array([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1],
                      1.0 + 2 * R[2, 2] - tr])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# --- the model (eq. 36) ---------------------------------------------------------------------
def inertia_matrix(ratios: np.ndarray) -> np.ndarray:
    """Inertia-ratio matrix I (…, 3, 3) of eq. (31) from [Iyy, Izz, Ixy, Ixz, Iyz] (…, 5)."""
    r = np.asarray(ratios, float)
    Iyy, Izz, Ixy, Ixz, Iyz = r[..., 0], r[..., 1], r[..., 2], r[..., 3], r[..., 4]
    one = np.ones_like(Iyy)
    return np.stack([np.stack([one, Ixy, Ixz], -1), np.stack([Ixy, Iyy, Iyz], -1),
                     np.stack([Ixz, Iyz, Izz], -1)], -2)


def is_rigid_body_inertia(ratios: np.ndarray) -> bool:
    """Whether inertia ratios [Iyy, Izz, Ixy, Ixz, Iyz] (5,) (eq. 31) are those of a rigid
    body: the principal moments of ``inertia_matrix`` positive and each at most the sum of
    the other two (the triangle inequality of a mass distribution)."""
    lam = np.linalg.eigvalsh(inertia_matrix(ratios))
    return bool(lam[0] > 0.0 and lam[2] <= lam[0] + lam[1])


def ratios_from_inertia(J: np.ndarray) -> np.ndarray:
    """[Iyy, Izz, Ixy, Ixz, Iyz] / Ixx (5,) of an inertia matrix J (3, 3) (eq. 31)."""
    return np.array([J[i, j] for i, j in _INERTIA_IDX]) / J[0, 0]


def _inv3(I: np.ndarray) -> np.ndarray:
    """Inverse of symmetric (…, 3, 3) matrices by the adjugate (faster than linalg.inv)."""
    a, b, c = I[..., 0, 0], I[..., 0, 1], I[..., 0, 2]
    d, e, f = I[..., 1, 1], I[..., 1, 2], I[..., 2, 2]
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    det = a * A + b * B + c * C
    adj = np.stack([np.stack([A, B, C], -1), np.stack([B, D, E], -1),
                    np.stack([C, E, F], -1)], -2)
    return adj / det[..., None, None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _derivative(x: np.ndarray, I: np.ndarray, I_inv: np.ndarray) -> np.ndarray:
    """ẋ (…, 12) of eq. (36), w = 0, with I and I⁻¹ given (they are constant, İ = 0)."""
    out = np.zeros_like(x)
    w = x[..., 4:7]
    Iw = np.einsum("...ij,...j->...i", I, w)
    out[..., 4:7] = -np.einsum("...ij,...j->...i", I_inv, _cross(w, Iw))   # Euler, eq. (32)
    qw, qx, qy, qz = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    w0, w1, w2 = 0.5 * x[..., 4], 0.5 * x[..., 5], 0.5 * x[..., 6]
    out[..., 0] = -qx * w0 - qy * w1 - qz * w2                            # ½ q ⊗ [0, ω],
    out[..., 1] = qw * w0 + qy * w2 - qz * w1                             # eq. (28)
    out[..., 2] = qw * w1 - qx * w2 + qz * w0
    out[..., 3] = qw * w2 + qx * w1 - qy * w0
    return out


def state_derivative(x: np.ndarray) -> np.ndarray:
    """ẋ (…, 12) of eq. (36) with w = 0: q̇ = ½ q ⊗ [0, ω], ω̇ = −I⁻¹ (ω × I ω), İ = 0."""
    I = inertia_matrix(x[..., 7:12])
    return _derivative(x, I, _inv3(I))


def _normalize_q(x: np.ndarray) -> np.ndarray:
    q = x[..., 0:4] / np.linalg.norm(x[..., 0:4], axis=-1, keepdims=True)
    return np.concatenate([q, x[..., 4:]], axis=-1)


def fx(x: np.ndarray, dt: float, substeps: int = 2) -> np.ndarray:
    """Process model: propagate nominal states x (…, 12) over dt [s] by RK4 substeps."""
    I = inertia_matrix(x[..., 7:12])
    I_inv = _inv3(I)
    h = dt / substeps
    for _ in range(substeps):
        k1 = _derivative(x, I, I_inv)
        k2 = _derivative(x + 0.5 * h * k1, I, I_inv)
        k3 = _derivative(x + 0.5 * h * k2, I, I_inv)
        k4 = _derivative(x + h * k3, I, I_inv)
        x = _normalize_q(x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4))
    return x


def _pattern(v: np.ndarray) -> np.ndarray:
    """(3, 5) ∂(dI v)/∂(I_v) for I_v = [Iyy, Izz, Ixy, Ixz, Iyz] (the matrices of eq. 40)."""
    return np.array([[0.0, 0.0, v[1], v[2], 0.0],
                     [v[1], 0.0, v[0], 0.0, v[2]],
                     [0.0, v[2], 0.0, v[0], v[1]]])


def _jacobian(w: np.ndarray, I: np.ndarray, I_inv: np.ndarray) -> np.ndarray:
    A = np.zeros((NE, NE))
    Sw = skew(w)
    Iw = I @ w
    m = I_inv @ _cross(w, Iw)                                       # [m1 m2 m3], eq. (40)
    A[0:3, 0:3] = -Sw
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 3:6] = I_inv @ (skew(Iw) - Sw @ I)                       # N(Î, ω̂)
    A[3:6, 6:11] = I_inv @ (_pattern(m) - Sw @ _pattern(w))          # M(Î, ω̂)
    return A


def error_jacobian(x: np.ndarray) -> np.ndarray:
    """A (11, 11) = ∂(δẋ)/∂(δx) at the nominal state x (12,), eqs. (39)-(40) in δθ form.

    δθ̇ = −[ω̂×] δθ + δω (the paper's δq13 block is this halved),
    δω̇ = N(Î, ω̂) δω + M(Î, ω̂) δI,  δİ = 0.
    """
    I = inertia_matrix(x[7:12])
    return _jacobian(x[4:7], I, _inv3(I))


def inertia_process_noise(x: np.ndarray, P_II: np.ndarray, dt: float) -> np.ndarray:
    """Attitude/rate process noise (11, 11) [rad², rad²/s²] standing for the inertia error.

    First-order effect of δI over one step dt [s] at the nominal state x (12,) with the
    inertia block P_II (5, 5) of the error covariance: δω̇ = M(Î, ω̂) δI (eq. 40), so over
    one step δω ≈ M δI dt and δθ ≈ M δI dt²/2; with G = [M dt²/2; M dt] (6, 5) the
    returned matrix holds G P_II Gᵀ in its δθ/δω block, zeros elsewhere.  Not in the
    paper (docs/estimation-notes.md): it shrinks with P_II, so early on the filter follows
    the measurements and late it trusts the dynamics.
    """
    I = inertia_matrix(x[7:12])
    I_inv = _inv3(I)
    w = x[4:7]
    m = I_inv @ _cross(w, I @ w)
    M = I_inv @ (_pattern(m) - skew(w) @ _pattern(w))                  # (3, 5), eq. (40)
    G = np.vstack([0.5 * dt * dt * M, dt * M])
    Q = np.zeros((NE, NE))
    Q[0:6, 0:6] = G @ P_II @ G.T
    return Q


def fx_and_phi(x: np.ndarray, dt: float, substeps: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Propagated state (12,) and error-state transition Φ (11, 11) over dt, both by RK4.

    Φ̇ = A(x(t)) Φ is integrated with the same RK4 stages as the state (A at each stage).
    """
    I = inertia_matrix(x[7:12])
    I_inv = _inv3(I)
    h = dt / substeps
    Phi = np.eye(NE)
    for _ in range(substeps):
        k1 = _derivative(x, I, I_inv)
        x2 = x + 0.5 * h * k1
        k2 = _derivative(x2, I, I_inv)
        x3 = x + 0.5 * h * k2
        k3 = _derivative(x3, I, I_inv)
        x4 = x + h * k3
        k4 = _derivative(x4, I, I_inv)
        P1 = _jacobian(x[4:7], I, I_inv) @ Phi
        P2 = _jacobian(x2[4:7], I, I_inv) @ (Phi + 0.5 * h * P1)
        P3 = _jacobian(x3[4:7], I, I_inv) @ (Phi + 0.5 * h * P2)
        P4 = _jacobian(x4[4:7], I, I_inv) @ (Phi + h * P3)
        Phi = Phi + (h / 6.0) * (P1 + 2 * P2 + 2 * P3 + P4)
        x = _normalize_q(x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4))
    return x, Phi


def fx_and_phi_fast(x: np.ndarray, dt: float, substeps: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Propagated state (12,) by RK4 (``fx``) and Φ (11, 11) ≈ exp(A(x̄) dt), 3rd order.

    A is taken at the midpoint rate ω̄ = (ω(t) + ω(t+dt))/2 (I is constant), so Φ is exact
    to O(dt³ ‖dA/dt‖) — ~1e-7 for the paper's 0.1 s step and 6 °/s spin — at one Jacobian
    per step instead of the four RK4 stages × substeps of ``fx_and_phi``.
    """
    I = inertia_matrix(x[7:12])
    I_inv = _inv3(I)
    x1 = fx(x, dt, substeps)
    Ah = _jacobian(0.5 * (x[4:7] + x1[4:7]), I, I_inv) * dt
    Ah2 = Ah @ Ah
    return x1, np.eye(NE) + Ah + Ah2 / 2.0 + Ah2 @ Ah / 6.0


def state_add(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """x ⊕ δx for (…, 12) ⊕ (…, 11): q ⊗ exp(δθ), ω + δω, I + δI (eq. 35)."""
    q = qmul(x[..., 0:4], qexp(dx[..., 0:3]))
    return np.concatenate([q, x[..., 4:] + dx[..., 3:]], axis=-1)


def state_residual(xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """δx (…, 11) with xa = xb ⊕ δx."""
    dth = qlog(qmul(qconj(xb[..., 0:4]), xa[..., 0:4]))
    return np.concatenate([dth, xa[..., 4:] - xb[..., 4:]], axis=-1)


def hx(x: np.ndarray) -> np.ndarray:
    """Measurement model (eq. 27 without noise): the attitude q_eci_from_tgt (…, 4)."""
    return x[..., 0:4]


def residual_z(z: np.ndarray, z_ref: np.ndarray) -> np.ndarray:
    """Attitude measurement residual (…, 3) [rad]: rotvec(z_ref⁻¹ ⊗ z), eq. (41) ×2."""
    return qlog(qmul(qconj(z_ref), z))


H_ATT = np.hstack([np.eye(3), np.zeros((3, 8))])


# --- filters ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class RotState:
    """Estimate of the rotational state at time t.

    x : (12,) nominal state (module docstring); P : (11, 11) error-state covariance
    """

    t: float
    x: np.ndarray
    P: np.ndarray

    @property
    def q_eci_from_tgt(self) -> np.ndarray:
        return self.x[0:4]

    @property
    def q_tgt_from_eci(self) -> np.ndarray:
        q = qconj(self.x[0:4])
        return q if q[0] >= 0 else -q

    @property
    def omega_tgt(self) -> np.ndarray:
        return self.x[4:7]

    @property
    def ratios(self) -> np.ndarray:
        return self.x[7:12]

    @classmethod
    def from_parts(cls, t: float, q_tgt_from_eci: np.ndarray, omega_tgt: np.ndarray,
                   ratios: np.ndarray, P: np.ndarray) -> "RotState":
        x = np.concatenate([qconj(np.asarray(q_tgt_from_eci, float)), omega_tgt, ratios])
        return cls(t=float(t), x=x, P=np.asarray(P, float))


class RotationalEKF:
    """Multiplicative EKF (section 5.3).  ``predict`` and ``update`` return new states.

    Q_proc : (11, 11) per-step process noise on the error state
    R_meas : (3, 3) default measurement noise on δθ [rad²]
    """

    name = "ekf"

    def __init__(self, Q_proc: np.ndarray, R_meas: np.ndarray, substeps: int = 2,
                 fx_phi: Callable = fx_and_phi_fast):
        self.Q_proc = np.asarray(Q_proc, float)
        self.R_meas = np.asarray(R_meas, float)
        self.substeps = substeps
        self.fx_phi = fx_phi

    def predict(self, s: RotState, dt: float, Q: np.ndarray | None = None) -> RotState:
        """Time update; Q (11, 11) replaces Q_proc for this step when given."""
        Q = self.Q_proc if Q is None else Q
        x, Phi = self.fx_phi(s.x, dt, self.substeps)                       # eq. (44)
        P = check_pd(Phi @ s.P @ Phi.T + Q, f"{self.name} predict t={s.t + dt:.3f}s")
        return RotState(t=s.t + dt, x=x, P=P)

    def update(self, s: RotState, q_meas_eci_from_tgt: np.ndarray,
               R_meas: np.ndarray | None = None) -> tuple[RotState, Innovation]:
        R = self.R_meas if R_meas is None else R_meas
        y = residual_z(q_meas_eci_from_tgt, hx(s.x))                       # eq. (41)
        dx, P, inn = linear_update(s.P, H_ATT, R, y, f"{self.name} update t={s.t:.3f}s")
        return RotState(t=s.t, x=state_add(s.x, dx), P=P), inn              # eqs. (45), (35)


class RotationalUKF:
    """Error-state UKF (section 5.4) with the scaled unscented transform (eqs. 46-50).

    Sigma points δχ = ±√((n+λ) P) columns on the 11-dim error state, mapped to nominal
    states as x̂ ⊕ δχ; λ = α² (n + κ) − n (eq. 47), weights of eq. (49).  With deviations
    taken from the central sigma point, Σ W⁽ᶜ⁾ (χ − x̄)(χ − x̄)ᵀ equals
    Σ_{i≥1} W_i χ_i χ_iᵀ + (β − α²) x̄ x̄ᵀ exactly; that form is used because it avoids the
    cancellation of the huge W₀ (≈ −4·10⁴ for α = 0.005).
    """

    name = "ukf"

    def __init__(self, Q_proc: np.ndarray, R_meas: np.ndarray, alpha: float = 0.005,
                 beta: float = 3.0, kappa: float = 0.0, substeps: int = 2,
                 fx: Callable = fx, hx: Callable = hx, residual_z: Callable = residual_z):
        self.Q_proc = np.asarray(Q_proc, float)
        self.R_meas = np.asarray(R_meas, float)
        self.alpha, self.beta, self.kappa = alpha, beta, kappa
        self.substeps = substeps
        self.fx, self.hx, self.residual_z = fx, hx, residual_z
        n = NE
        self.lam = alpha**2 * (n + kappa) - n                               # eq. (47)
        self.w_i = 0.5 / (n + self.lam)                                     # eq. (49)

    def _sigma(self, s: RotState, where: str) -> np.ndarray:
        """Error-state offsets (2n+1, 11): 0, +columns, −columns of √((n+λ) P)."""
        try:
            L = np.linalg.cholesky((NE + self.lam) * s.P)
        except np.linalg.LinAlgError:
            raise CovarianceError(f"{where}: covariance is not positive definite") from None
        return np.vstack([np.zeros(NE), L.T, -L.T])                         # eq. (46)

    def _moments(self, d: np.ndarray, e: np.ndarray | None = None):
        """Weighted mean of offsets d (2n+1, k) (d[0] = 0) and cross covariance with e."""
        mean_d = self.w_i * d[1:].sum(axis=0)
        if e is None:
            e, mean_e = d, mean_d
        else:
            mean_e = self.w_i * e[1:].sum(axis=0)
        c = self.beta - self.alpha**2
        C = self.w_i * d[1:].T @ e[1:] + c * np.outer(mean_d, mean_e)
        return mean_d, mean_e, C

    def predict(self, s: RotState, dt: float, Q: np.ndarray | None = None) -> RotState:
        """Time update; Q (11, 11) replaces Q_proc for this step when given."""
        where = f"{self.name} predict t={s.t + dt:.3f}s"
        chi = state_add(s.x[None, :], self._sigma(s, where))
        chi = self.fx(chi, dt, self.substeps)                               # eq. (48)
        d = state_residual(chi, chi[0][None, :])
        mean_d, _, P = self._moments(d)
        x = state_add(chi[0], mean_d)
        P = check_pd(P + (self.Q_proc if Q is None else Q), where)
        return RotState(t=s.t + dt, x=x, P=P)

    def update(self, s: RotState, q_meas_eci_from_tgt: np.ndarray,
               R_meas: np.ndarray | None = None) -> tuple[RotState, Innovation]:
        where = f"{self.name} update t={s.t:.3f}s"
        R = self.R_meas if R_meas is None else R_meas
        dchi = self._sigma(s, where)
        chi = state_add(s.x[None, :], dchi)
        z_ref = self.hx(s.x)
        gam = self.residual_z(self.hx(chi), z_ref[None, :])                 # γ = h(χ)
        gam = gam - gam[0]
        _, z_mean, Pxy = self._moments(dchi, gam)
        _, _, Pyy = self._moments(gam)
        S = symmetrize(Pyy + R)                                             # eq. (50)
        y = self.residual_z(q_meas_eci_from_tgt, z_ref) - z_mean
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise CovarianceError(f"{where}: innovation covariance is not PD") from None
        K = np.linalg.solve(L.T, np.linalg.solve(L, Pxy.T)).T
        w = np.linalg.solve(L, y)
        P = check_pd(s.P - K @ S @ K.T, where)
        x = state_add(s.x, K @ y)
        return RotState(t=s.t, x=x, P=P), Innovation(y=y, S=S, nis=float(w @ w))
