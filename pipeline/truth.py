"""Truth simulation: two-body orbits in ECI, the chaser on LVLH, the tumbling target.

The truth deliberately does not use the Clohessy-Wiltshire model the filters use: both
satellites follow the full two-body equations, integrated numerically in ECI.  To keep
the 10 m separation exact in float64 the chaser is integrated as the ECI offset
δ = r_chs − r_tgt, whose acceleration −μ[(r+δ)/|r+δ|³ − r/|r|³] is the exact two-body
difference (no linearisation).  The target's attitude follows Euler's equations with the
full inertia tensor (paper eqs. 28-29 with w = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from estimators.rotations import dcm_from_quat, quat_from_dcm, quat_mul, quat_normalize
from scenes.config import OrbitElements, Scenario

RTOL = 1e-12


def kepler_E(M: float, e: float) -> float:
    """Eccentric anomaly [rad] from mean anomaly M [rad] (Newton, |ΔE| < 1e-15)."""
    E = M if e < 0.8 else np.pi
    for _ in range(50):
        dE = (E - e * np.sin(E) - M) / (1.0 - e * np.cos(E))
        E -= dE
        if abs(dE) < 1e-15:
            break
    return E


def elements_to_eci(el: OrbitElements, mu: float) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and velocity [m/s] in ECI from classical elements (angles in degrees)."""
    a = el.a_km * 1e3
    e = el.e
    E = kepler_E(np.deg2rad(el.mean_anomaly_deg), e)
    nu = 2.0 * np.arctan2(np.sqrt(1 + e) * np.sin(E / 2), np.sqrt(1 - e) * np.cos(E / 2))
    p = a * (1 - e**2)
    r = p / (1 + e * np.cos(nu))
    r_pf = np.array([r * np.cos(nu), r * np.sin(nu), 0.0])
    v_pf = np.sqrt(mu / p) * np.array([-np.sin(nu), e + np.cos(nu), 0.0])
    O, i, w = np.deg2rad([el.raan_deg, el.i_deg, el.argp_deg])
    cO, sO, ci, si, cw, sw = np.cos(O), np.sin(O), np.cos(i), np.sin(i), np.cos(w), np.sin(w)
    R = np.array([[cO * cw - sO * sw * ci, -cO * sw - sO * cw * ci, sO * si],
                  [sO * cw + cO * sw * ci, -sO * sw + cO * cw * ci, -cO * si],
                  [sw * si, cw * si, ci]])
    return R @ r_pf, R @ v_pf


def R_lvlh_from_eci(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(3, 3) ECI -> LVLH: x radial outward, y along-track, z orbit normal."""
    x = r / np.linalg.norm(r)
    z = np.cross(r, v)
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return np.vstack([x, y, z])


def two_body_rhs(mu: float):
    """RHS of [r_tgt, v_tgt, δr, δv] (12,) under exact two-body gravity."""
    def f(_t, s):
        r, v, d, dv = s[0:3], s[3:6], s[6:9], s[9:12]
        nr = np.linalg.norm(r)
        rc = r + d
        nrc = np.linalg.norm(rc)
        a_t = -mu * r / nr**3
        # exact difference, arranged to avoid cancellation: a_c - a_t
        a_d = -mu * (d / nrc**3 + r * (1.0 / nrc**3 - 1.0 / nr**3))
        return np.concatenate([v, a_t, dv, a_d])
    return f


def rigid_body_rhs(J: np.ndarray):
    """RHS of [q_eci_from_body (4), ω_body (3)]: q̇ = ½ q ⊗ [0, ω], J ω̇ = −ω × Jω."""
    J_inv = np.linalg.inv(J)

    def f(_t, s):
        q, w = s[:4], s[4:]
        qdot = 0.5 * quat_mul(q, np.concatenate(([0.0], w)))
        wdot = J_inv @ (-np.cross(w, J @ w))
        return np.concatenate([qdot, wdot])
    return f


def in_cylindrical_shadow(r_eci: np.ndarray, sun_eci: np.ndarray, R_earth: float) -> np.ndarray:
    """(N,) bool: inside Earth's cylindrical shadow (behind Earth and within its radius)."""
    r_eci = np.atleast_2d(r_eci)
    along = r_eci @ sun_eci
    perp = np.linalg.norm(r_eci - along[:, None] * sun_eci, axis=1)
    return (along < 0) & (perp < R_earth)


@dataclass(frozen=True)
class Truth:
    """The world sampled at the camera times.  Truth only: never for the estimators.

    t : (N,) [s]
    rho_lvlh, rhodot_lvlh : (N, 3) — target CoM -> chaser CoM in target LVLH [m], [m/s]
    q_body_from_eci : (N, 4) — target attitude (scalar first)
    omega_body : (N, 3) — target angular velocity in body [rad/s]
    q_chs_from_eci : (N, 4) — chaser attitude (known to the chaser's AOCS)
    R_lvlh_from_chs : (N, 3, 3) — chaser body to target LVLH (≈ I, paper eq. 14)
    r_tgt_eci : (N, 3) — target position [m]
    sun_cam, earth_cam : (N, 3) — unit vectors to the sun / Earth centre in cam
    eclipse : (N,) bool — target in Earth's cylindrical shadow
    """

    t: np.ndarray
    rho_lvlh: np.ndarray
    rhodot_lvlh: np.ndarray
    q_body_from_eci: np.ndarray
    omega_body: np.ndarray
    q_chs_from_eci: np.ndarray
    R_lvlh_from_chs: np.ndarray
    r_tgt_eci: np.ndarray
    p_com_cam: np.ndarray
    R_cam_from_body: np.ndarray
    sun_cam: np.ndarray
    earth_cam: np.ndarray
    eclipse: np.ndarray

    COLUMNS = (["t"] + [f"rho_{a}_m" for a in "xyz"] + [f"rhodot_{a}_m_s" for a in "xyz"]
               + [f"q_body_from_eci_{a}" for a in "wxyz"]
               + [f"omega_body_{a}_rad_s" for a in "xyz"]
               + [f"q_chs_from_eci_{a}" for a in "wxyz"]
               + [f"r_tgt_eci_{a}_m" for a in "xyz"]
               + [f"p_com_cam_{a}_m" for a in "xyz"]
               + [f"sun_cam_{a}" for a in "xyz"] + [f"earth_cam_{a}" for a in "xyz"]
               + ["eclipse"])

    def table(self) -> np.ndarray:
        """(N, len(COLUMNS)) array in the order of :attr:`COLUMNS` (for truth.csv)."""
        return np.column_stack([self.t, self.rho_lvlh, self.rhodot_lvlh, self.q_body_from_eci,
                                self.omega_body, self.q_chs_from_eci, self.r_tgt_eci,
                                self.p_com_cam, self.sun_cam, self.earth_cam,
                                self.eclipse.astype(float)])

    def __len__(self) -> int:
        return len(self.t)


def propagate_orbits(scn: Scenario, t: np.ndarray):
    """Integrate both orbits; returns r_t, v_t, δr, δv sampled at t (each (N, 3))."""
    mu = scn.environment.mu_m3_s2
    r_t, v_t = elements_to_eci(scn.orbit.target, mu)
    r_c, v_c = elements_to_eci(scn.orbit.chaser, mu)
    s0 = np.concatenate([r_t, v_t, r_c - r_t, v_c - v_t])
    if len(t) == 1:                       # a single frame: nothing to integrate
        return r_t[None], v_t[None], s0[None, 6:9], s0[None, 9:12]
    # atol per component: 1e-6 m on the 6700 km orbit, 1e-12 m on the 10 m offset
    atol = np.array([1e-6] * 3 + [1e-9] * 3 + [1e-12] * 3 + [1e-15] * 3)
    sol = solve_ivp(two_body_rhs(mu), (t[0], t[-1]), s0, method="DOP853", t_eval=t,
                    rtol=RTOL, atol=atol)
    if not sol.success:
        raise RuntimeError(f"orbit integration failed: {sol.message}")
    y = sol.y.T
    return y[:, 0:3], y[:, 3:6], y[:, 6:9], y[:, 9:12]


def propagate_attitude(J: np.ndarray, q0_eci_from_body: np.ndarray, omega0_body: np.ndarray,
                       t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Torque-free rigid body: q_eci_from_body (N, 4) and ω_body (N, 3) at t."""
    s0 = np.concatenate([q0_eci_from_body, omega0_body])
    if len(t) == 1:
        return s0[None, :4] / np.linalg.norm(s0[:4]), s0[None, 4:]
    sol = solve_ivp(rigid_body_rhs(J), (t[0], t[-1]), s0, method="DOP853", t_eval=t,
                    rtol=RTOL, atol=1e-14)
    if not sol.success:
        raise RuntimeError(f"attitude integration failed: {sol.message}")
    q = sol.y[:4].T
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q, sol.y[4:].T


def simulate_truth(scn: Scenario, t: np.ndarray | None = None) -> Truth:
    """Sample the whole world at the camera times of the scenario (or at ``t``)."""
    if t is None:
        t = np.arange(scn.run.n_steps) * scn.run.dt_s
    t = np.asarray(t, dtype=float)
    r_t, v_t, d_r, d_v = propagate_orbits(scn, t)
    r_c, v_c = r_t + d_r, v_t + d_v
    R_cam_from_chs = np.asarray(scn.camera.R_cam_from_chs, dtype=float)
    p_cam_chs = np.asarray(scn.camera.left_position_chs_m, dtype=float)

    R_lt = np.array([R_lvlh_from_eci(r, v) for r, v in zip(r_t, v_t)])    # target LVLH
    R_chs = np.array([R_lvlh_from_eci(r, v) for r, v in zip(r_c, v_c)])   # chaser = its LVLH
    w_lvlh = np.cross(r_t, v_t) / np.einsum("ij,ij->i", r_t, r_t)[:, None]  # ECI [rad/s]
    rho = np.einsum("nij,nj->ni", R_lt, d_r)
    rhodot = np.einsum("nij,nj->ni", R_lt, d_v - np.cross(w_lvlh, d_r))

    # target initially aligned with its orbital frame: R_eci_from_body(0) = R_eci_from_lvlh(0)
    q0 = quat_from_dcm(R_lt[0].T)
    omega0 = np.deg2rad(scn.target.omega0_deg_s)
    q_eb, omega = propagate_attitude(scn.target.inertia, q0, omega0, t)
    q_be = q_eb * np.array([1.0, -1.0, -1.0, -1.0])
    q_be = np.array([quat_normalize(q) for q in q_be])
    R_eb = np.array([dcm_from_quat(q) for q in q_eb])

    R_cam_from_eci = np.einsum("ij,njk->nik", R_cam_from_chs, R_chs)
    # target CoM in cam: chaser->target = -δ in ECI, minus the camera's offset on the chaser
    p_com_cam = (np.einsum("nij,nj->ni", R_cam_from_eci, -d_r) - R_cam_from_chs @ p_cam_chs)
    R_cam_from_body = np.einsum("nij,njk->nik", R_cam_from_eci, R_eb)

    sun = np.asarray(scn.environment.sun_dir_eci, dtype=float)
    sun_cam = R_cam_from_eci @ sun
    earth_eci = -r_t / np.linalg.norm(r_t, axis=1, keepdims=True)
    earth_cam = np.einsum("nij,nj->ni", R_cam_from_eci, earth_eci)
    eclipse = in_cylindrical_shadow(r_t, sun, scn.environment.earth_radius_m)

    return Truth(t=t, rho_lvlh=rho, rhodot_lvlh=rhodot, q_body_from_eci=q_be,
                 omega_body=omega, q_chs_from_eci=np.array([quat_from_dcm(R) for R in R_chs]),
                 R_lvlh_from_chs=np.einsum("nij,nkj->nik", R_lt, R_chs), r_tgt_eci=r_t,
                 p_com_cam=p_com_cam, R_cam_from_body=R_cam_from_body, sun_cam=sun_cam,
                 earth_cam=earth_cam, eclipse=eclipse)
