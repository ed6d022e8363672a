"""Truth simulator: two-body relative motion against the CW closed form, rigid-body
invariants, frames and eclipse geometry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from estimators.rotations import dcm_from_quat
from pipeline.truth import elements_to_eci, in_cylindrical_shadow, simulate_truth


def cw_closed_form(rho0, v0, n, t):
    """Clohessy-Wiltshire solution (x radial, y along-track, z normal), e.g. Vallado
    4th ed. eq. 6-66 / Curtis eq. 7.53 in the LVLH axes of paper eq. (12)."""
    x0, y0, z0 = rho0
    vx, vy, vz = v0
    s, c = np.sin(n * t), np.cos(n * t)
    x = 4 * x0 - 3 * x0 * c + vx / n * s + 2 * vy / n * (1 - c)
    y = 6 * x0 * (s - n * t) + y0 - 2 * vx / n * (1 - c) + vy / n * (4 * s - 3 * n * t)
    z = z0 * c + vz / n * s
    return np.column_stack([x, y, z])


@pytest.mark.parametrize("chaser_over", [{}, {"orbit.chaser.i_deg": 1e-4},
                                         {"orbit.chaser.e": 5e-7}],
                         ids=["paper hold", "out of plane", "in-plane ellipse"])
def test_cw_matches_two_body(paper, chaser_over):
    """Error budget: CW drops the second-order gravity-gradient terms.  Their acceleration
    is bounded by 6 μ|ρ|²/r⁴ (second derivative of μ r/|r|³ along ρ); over t that moves the
    chaser by at most 3 μ |ρ|² t²/r⁴, which we double for the O(nt) coupling through the CW
    dynamics.  With r = 6700 km, |ρ| <= 15 m, t = 300 s this is ~2.6e-5 m; the integrator
    adds < 1e-9 m.  A frame or sign error in the truth would give metres."""
    scn = paper.with_overrides(**chaser_over)
    t = np.linspace(0.0, 300.0, 301)
    tr = simulate_truth(scn, t)
    mu, r = scn.environment.mu_m3_s2, scn.orbit.target.a_km * 1e3
    n = np.sqrt(mu / r**3)
    cw = cw_closed_form(tr.rho_lvlh[0], tr.rhodot_lvlh[0], n, t)
    rho_max = np.linalg.norm(tr.rho_lvlh, axis=1).max()
    budget_m = 2 * 3 * mu * rho_max**2 * t[-1] ** 2 / r**4 + 1e-9
    err = np.linalg.norm(cw - tr.rho_lvlh, axis=1).max()
    assert rho_max < 15.0
    assert err <= budget_m, (err, budget_m)


def test_paper_geometry(paper, paper_truth):
    tr = paper_truth
    # chaser ~9.94 m behind the target along-track (Table 1), held there
    assert np.allclose(tr.rho_lvlh[0], [0, -6700e3 * np.deg2rad(8.5e-5), 0], atol=1e-4)
    assert np.abs(tr.rho_lvlh - tr.rho_lvlh[0]).max() < 1e-5
    # target straight ahead of the rig: CoM 0.25 m to the right of the left camera's axis
    assert np.allclose(tr.p_com_cam[0], [0.25, 0.0, 9.93965 - 0.55], atol=1e-4)
    # initially aligned with its orbital frame: body axes = target LVLH = chaser axes here
    # (the two LVLH frames differ by the 8.5e-5 deg phase angle, 1.5e-6 rad)
    R_cam_from_chs = np.asarray(paper.camera.R_cam_from_chs)
    assert np.allclose(tr.R_cam_from_body[0], R_cam_from_chs, atol=2e-6)
    assert np.allclose(tr.R_lvlh_from_chs[0], np.eye(3), atol=2e-6)
    assert np.allclose(tr.omega_body[0], np.deg2rad([2.5, 5.0, 3.0]))
    assert not tr.eclipse.any()


def test_rigid_body_invariants(paper, paper_truth):
    """Torque-free motion conserves kinetic energy and the inertial angular momentum."""
    J = paper.target.inertia
    w = paper_truth.omega_body
    T = 0.5 * np.einsum("ni,ij,nj->n", w, J, w)
    R_eb = np.array([dcm_from_quat(q).T for q in paper_truth.q_body_from_eci])
    h = np.einsum("nij,jk,nk->ni", R_eb, J, w)
    assert np.abs(T / T[0] - 1).max() <= 1e-9
    assert (np.linalg.norm(h - h[0], axis=1) / np.linalg.norm(h[0])).max() <= 1e-9


def test_attitude_matches_independent_integration(paper, paper_truth):
    """Cross-check against a DCM integrated with scipy's RK45 (another scheme, other state)."""
    J = paper.target.inertia
    Ji = np.linalg.inv(J)

    def f(_t, s):
        R, w = s[:9].reshape(3, 3), s[9:]
        Rdot = R @ np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return np.concatenate([Rdot.ravel(), Ji @ (-np.cross(w, J @ w))])

    R0 = dcm_from_quat(paper_truth.q_body_from_eci[0]).T
    t = paper_truth.t[::100]
    sol = solve_ivp(f, (0, t[-1]), np.concatenate([R0.ravel(), paper_truth.omega_body[0]]),
                    t_eval=t, rtol=1e-11, atol=1e-13, method="RK45")
    for k, Rf in enumerate(sol.y[:9].T.reshape(-1, 3, 3)):
        R_truth = dcm_from_quat(paper_truth.q_body_from_eci[100 * k]).T
        # Frobenius distance ~ sqrt(2) x angle [rad]; robust to RK45's tiny non-orthogonality
        assert np.linalg.norm(Rf - R_truth) < 1e-8


def test_elements_circular_speed(paper):
    r, v = elements_to_eci(paper.orbit.target, paper.environment.mu_m3_s2)
    assert np.isclose(np.linalg.norm(r), 6700e3, rtol=1e-14)
    assert np.isclose(np.linalg.norm(v), np.sqrt(paper.environment.mu_m3_s2 / 6700e3), rtol=1e-14)
    assert abs(r @ v) < 1e-6


def test_cylindrical_shadow():
    sun = np.array([1.0, 0, 0])
    R = 6378e3
    pts = np.array([[7000e3, 0, 0], [-7000e3, 0, 0], [-7000e3, 6500e3, 0], [0, 7000e3, 0]])
    assert in_cylindrical_shadow(pts, sun, R).tolist() == [False, True, False, False]


def test_eclipse_flag_in_run(paper):
    """Sun placed behind the Earth as seen from the target -> eclipse for the whole run."""
    scn = paper.with_overrides(**{"environment.sun_dir_eci": (-1.0, 0.0, 0.0),
                                  "run.duration_s": 2.0})
    assert simulate_truth(scn).eclipse.all()


def test_single_frame_run(paper):
    """A duration shorter than one camera period still gives the t = 0 frame."""
    scn = paper.with_overrides(**{"run.duration_s": 0.05})
    tr = simulate_truth(scn)
    assert len(tr) == 1
    assert np.allclose(tr.rho_lvlh[0], simulate_truth(paper, np.array([0.0, 0.1])).rho_lvlh[0])


def test_eclipse_entry_matches_the_cylinder_geometry(paper):
    """The paper orbit (circular, equatorial, radius a) enters the cylindrical shadow where
    r̂·ŝ = −√(1 − (R/a)²) on the way to the anti-sun side: with r̂ = (cos nt, sin nt, 0) and
    ŝ = cos β (cos λ, sin λ, 0) + sin β ẑ, at n t = λ + arccos(−√(1 − (R/a)²) / cos β).
    The truth's flag switches within one 0.1 s sample of that time (668.4 s)."""
    a = paper.orbit.target.a_km * 1e3
    s = np.asarray(paper.environment.sun_dir_eci, float)
    s /= np.linalg.norm(s)
    R = paper.environment.earth_radius_m
    n = np.sqrt(paper.environment.mu_m3_s2 / a**3)
    lam, cos_b = np.arctan2(s[1], s[0]), np.hypot(s[0], s[1])
    t_entry = (lam + np.arccos(-np.sqrt(1.0 - (R / a) ** 2) / cos_b)) % (2 * np.pi) / n
    assert t_entry == pytest.approx(668.4, abs=0.1)
    t = np.arange(0.0, 680.0, 0.1)                 # the orbits start at t[0]
    ecl = simulate_truth(paper, t).eclipse
    first = t[np.argmax(ecl)]
    assert not ecl[t < 660.0].any() and ecl[-1] and abs(first - t_entry) <= 0.1 + 1e-9
