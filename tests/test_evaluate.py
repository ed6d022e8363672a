"""Evaluation: metrics recover errors injected into a fake run, NEES of a consistent fake
lies in its χ² band, rendered-mode association and front-end metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from scipy.spatial.transform import Rotation
from scipy.stats import median_abs_deviation

from pipeline.evaluate import (FILTERS, RATIO_NAMES, associate_detections, chi2_band,
                               converged_time, evaluate_run, matrix_to_ratios, rotate_ratios,
                               target_surface, track_points, triad_R_frame_from_x)
from pipeline.io import read_csv, write_csv, write_json, write_text
from pipeline.rig import StereoRig
from pipeline.truth import Truth, simulate_truth
from scenes.config import PAPER_SCENARIO, load_scenario, scenario_to_dict

# Σf,0 of Table 2 points 1, 2, 3 worked by hand from eq. (2): c1 = p1p2/|p1p2| = −z_body,
# c3 ∥ p1p2 × p1p3 = (0,0,−1) × (−1,0,0) = +y_body, c2 = c3 × c1 = −x_body.
R_FEAT0_FROM_BODY_123 = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
ASSUMED_COM_FEAT0_M = np.array([0.3, -0.2, 0.7])

EST_COLUMNS = (["t", "n_features", "frame_k"] + [f"triad_q_{a}" for a in "wxyz"]
               + [f"quest_q_{a}" for a in "wxyz"]
               + [f"kf_{v}_{a}" for v in ("rho", "rhodot", "b") for a in "xyz"]
               + [f"kf_sig_{v}_{a}" for v in ("rho", "rhodot", "b") for a in "xyz"] + ["kf_nis"]
               + [c for f in FILTERS for c in
                  [f"{f}_q_{a}" for a in "wxyz"] + [f"{f}_omega_{a}" for a in "xyz"]
                  + [f"{f}_{r}" for r in RATIO_NAMES] + [f"{f}_sig_att_{a}" for a in "xyz"]
                  + [f"{f}_sig_omega_{a}" for a in "xyz"]
                  + [f"{f}_sig_{r}" for r in RATIO_NAMES] + [f"{f}_nis"]])


def small_scenario(seed: int = 0):
    """The paper scenario shortened to 60 s at 2 Hz with windows inside it."""
    return load_scenario(PAPER_SCENARIO).with_overrides(**{
        "run.duration_s": 60.0, "run.camera_rate_hz": 2.0, "run.seed": seed,
        "evaluation.convergence_s": 5.0, "evaluation.rotation_window_s": [10.0, 60.0],
        "evaluation.inertia_window_s": [30.0, 50.0]})


def target_truth(scn, truth: Truth) -> dict[str, np.ndarray]:
    """Truth in the filters' frames, built by hand (independent of pipeline.evaluate)."""
    R = R_FEAT0_FROM_BODY_123
    R_be = Rotation.from_quat(truth.q_body_from_eci, scalar_first=True).as_matrix()
    q_te = Rotation.from_matrix(R @ R_be).as_quat(scalar_first=True)
    p1 = scn.target.feature_positions()[1]
    J = R @ scn.target.inertia @ R.T
    return {"q": q_te, "omega": truth.omega_body @ R.T, "rho": truth.rho_lvlh,
            "rhodot": truth.rhodot_lvlh, "b": ASSUMED_COM_FEAT0_M - R @ (-p1),
            "ratios": matrix_to_ratios(J)}


def make_fake_run(run_dir: Path, scn, truth: Truth, rng: np.random.Generator | None = None,
                  scale: float = 1.0, frame_ids=(1, 2, 3)) -> dict[str, np.ndarray]:
    """Write a run directory whose estimates = truth + known errors; returns the errors.

    rng None: deterministic injected errors (patterns below).  rng given: errors drawn from
    the covariances written to covariances.npz (a consistent filter), times ``scale``.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text(run_dir / "scenario.toml", tomli_w.dumps(scenario_to_dict(scn)))
    write_csv(run_dir / "truth.csv", Truth.COLUMNS, truth.table())
    write_json(run_dir / "feature_map.json", {
        "frame_ids": list(frame_ids), "assumed_com_feat0_m": ASSUMED_COM_FEAT0_M.tolist(),
        "points_feat0_m": {}, "reframes": []})
    tt = target_truth(scn, truth)
    t = truth.t
    n = len(t)
    alt = (-1.0) ** np.arange(n)
    sig_kf = np.array([3e-3, 6e-3, 3e-3, 2e-4, 3e-4, 2e-4, 2e-3, 6e-3, 2e-3])
    sig_rot = np.concatenate([np.deg2rad([0.1, 0.2, 0.1]), np.deg2rad([0.01, 0.03, 0.01]),
                              [0.01, 0.02, 0.005, 0.004, 0.003]])
    A = np.random.default_rng(99).normal(size=(11, 11)) * 0.3
    Corr = np.eye(11) + A @ A.T / 11
    Corr[0, 3] = Corr[3, 0] = 0.9 * np.sqrt(Corr[0, 0] * Corr[3, 3])   # δθx-δωx strongly tied
    C = np.diag(sig_rot) @ Corr @ np.diag(sig_rot)                     # correlated SPD
    P_kf = np.broadcast_to(np.diag(sig_kf ** 2), (n, 9, 9)).copy()
    P_rot = np.broadcast_to(C, (n, 11, 11)).copy()
    if rng is None:
        err = {
            "triad": np.outer(alt, np.deg2rad([0.9, 0.3, 1.1])),
            "quest": np.outer(alt, np.deg2rad([0.5, 0.1, 0.6])),
            "pos": np.column_stack([2e-3 * np.sin(0.3 * t), 5e-3 * np.cos(0.2 * t),
                                    -3e-3 * np.sin(0.1 * t + 1)]),
            "vel": np.column_stack([1e-4 * alt, -2e-4 * alt, 1.5e-4 * np.sin(t)]),
            "b": np.where(t[:, None] < 5.0, 0.2, 1.0) * np.array([1e-3, -4e-3, 2e-3]),
        }
        for k, f in enumerate(FILTERS):
            err[f] = np.column_stack([
                np.outer(np.sin(0.05 * t), np.deg2rad([0.2, -0.3, 0.1]) * (k + 1)),
                np.outer(np.cos(0.07 * t), np.deg2rad([0.01, 0.02, -0.03]) * (k + 1)),
                np.outer(np.ones(n), [0.01, -0.02, 0.003, 0.0, -0.004]) * (k + 1)])
    else:
        Lk, Lr = np.linalg.cholesky(P_kf[0]), np.linalg.cholesky(C)
        e_kf = scale * rng.standard_normal((n, 9)) @ Lk.T
        err = {"triad": np.full((n, 3), np.nan), "quest": np.full((n, 3), np.nan),
               "pos": e_kf[:, :3], "vel": e_kf[:, 3:6], "b": e_kf[:, 6:]}
        for f in FILTERS:
            # the filters' error state [δθ, ω − ω̂, I − Î] ~ N(0, C); est = truth + err
            v = scale * rng.standard_normal((n, 11)) @ Lr.T
            err[f] = np.hstack([v[:, :3], -v[:, 3:]])

    def perturb(q, d):
        out = np.full((n, 4), np.nan)
        ok = np.all(np.isfinite(d), axis=1)
        out[ok] = (Rotation.from_rotvec(d[ok]) * Rotation.from_quat(q[ok], scalar_first=True)
                   ).as_quat(scalar_first=True)
        return out

    cols = {"t": t, "n_features": np.full(n, 6.0), "frame_k": np.zeros(n)}
    for name in ("triad", "quest"):
        q = perturb(tt["q"], err[name])
        cols.update({f"{name}_q_{a}": q[:, i] for i, a in enumerate("wxyz")})
    for v, key in (("rho", "pos"), ("rhodot", "vel"), ("b", "b")):
        base = tt[v] if v != "b" else np.broadcast_to(tt["b"], (n, 3))
        for i, a in enumerate("xyz"):
            cols[f"kf_{v}_{a}"] = base[:, i] + err[key][:, i]
    for i, c in enumerate(f"kf_sig_{v}_{a}" for v in ("rho", "rhodot", "b") for a in "xyz"):
        cols[c] = np.full(n, sig_kf[i])
    cols["kf_nis"] = np.full(n, 3.0)
    for f in FILTERS:
        e = err[f]
        q = perturb(tt["q"], e[:, :3])
        cols.update({f"{f}_q_{a}": q[:, i] for i, a in enumerate("wxyz")})
        cols.update({f"{f}_omega_{a}": tt["omega"][:, i] + e[:, 3 + i] for i, a in enumerate("xyz")})
        cols.update({f"{f}_{r}": tt["ratios"][i] + e[:, 6 + i] for i, r in enumerate(RATIO_NAMES)})
        sd = np.sqrt(np.diag(C))
        cols.update({f"{f}_sig_att_{a}": np.full(n, sd[i]) for i, a in enumerate("xyz")})
        cols.update({f"{f}_sig_omega_{a}": np.full(n, sd[3 + i]) for i, a in enumerate("xyz")})
        cols.update({f"{f}_sig_{r}": np.full(n, sd[6 + i]) for i, r in enumerate(RATIO_NAMES)})
        cols[f"{f}_nis"] = np.full(n, 3.0)
    write_csv(run_dir / "estimates.csv", EST_COLUMNS, np.column_stack([cols[c] for c in EST_COLUMNS]))
    np.savez(run_dir / "covariances.npz", t=t, P_kf=P_kf, P_ekf=P_rot, P_ukf=P_rot)
    write_json(run_dir / "timing.json", {"wall_s": 1.5, "render_s": 0.0, "front_end_s": 0.0,
                                         "estimation_s": 0.7})
    return {**err, "tt": tt}


@pytest.fixture(scope="module")
def small():
    scn = small_scenario()
    return scn, simulate_truth(scn)


def test_triad_frame_matches_hand_derivation(paper):
    pos = paper.target.feature_positions()
    R = triad_R_frame_from_x(pos[1], pos[2], pos[3])
    np.testing.assert_allclose(R, R_FEAT0_FROM_BODY_123, atol=1e-15)


def test_ratios_round_trip_to_body_axes(paper):
    # eq. (52): the paper's ratio matrix of eq. (51), Ixy/Ixx = 0.30 etc.
    body = matrix_to_ratios(paper.target.inertia)
    np.testing.assert_allclose(body, [1.3, 1.2, 0.30, 0.25, 0.15], atol=1e-12)
    tgt = rotate_ratios(body, R_FEAT0_FROM_BODY_123)
    np.testing.assert_allclose(rotate_ratios(tgt, R_FEAT0_FROM_BODY_123.T), body, atol=1e-12)


def test_robust_std_is_scipys_normal_scaled_mad_and_ignores_outlier_frames():
    from pipeline.evaluate import robust_std
    rng = np.random.default_rng(3)
    e = 0.4 * rng.standard_normal((4000, 3))
    np.testing.assert_allclose(robust_std(e, axis=0),
                               median_abs_deviation(e, axis=0, scale="normal"), rtol=1e-12)
    assert robust_std(e[:, 0]) == pytest.approx(0.4, rel=0.05)
    e[:40] = 60.0                                  # 1 % of frames far out (few points)
    assert robust_std(e[:, 0]) == pytest.approx(0.4, rel=0.07)
    assert e[:, 0].std() > 10 * 0.4                # where the sample σ is set by them


def test_metrics_recover_injected_errors(tmp_path, small):
    scn, truth = small
    err = make_fake_run(tmp_path, scn, truth)
    m = evaluate_run(tmp_path)
    assert json.loads((tmp_path / "metrics.json").read_text())["translation"] == m["translation"]
    t = truth.t
    atol_deg, atol_mm = 1e-9, 1e-6
    for name in ("triad", "quest"):
        np.testing.assert_allclose(m["attitude_determination"][name]["std_deg"],
                                   np.rad2deg(err[name]).std(axis=0, ddof=1), atol=atol_deg)
        np.testing.assert_allclose(   # scipy's MAD, scaled to a Gaussian's σ
            m["attitude_determination"][name]["robust_std_deg"],
            median_abs_deviation(np.rad2deg(err[name]), axis=0, scale="normal"), atol=atol_deg)
    win = t >= 5.0
    tr = m["translation"]
    np.testing.assert_allclose(tr["position_err_max_mm"],
                               1e3 * np.abs(err["pos"][win]).max(0), atol=atol_mm)
    np.testing.assert_allclose(tr["velocity_err_max_mm_s"],
                               1e3 * np.abs(err["vel"][win]).max(0), atol=atol_mm)
    np.testing.assert_allclose(tr["com_err_mm"], [1.0, 4.0, 2.0], atol=atol_mm)
    np.testing.assert_allclose(tr["com_true_mm"], 1e3 * err["tt"]["b"], atol=atol_mm)
    assert tr["converged_s"] == pytest.approx(0.0, abs=1e-9)   # all errors < tolerances
    spin = np.mean(err["tt"]["omega"], axis=0)
    spin /= np.linalg.norm(spin)
    b_err = np.array([1.0, -4.0, 2.0])
    assert tr["com_err_final_along_spin_mm"] == pytest.approx(abs(b_err @ spin), abs=1e-6)
    assert np.hypot(tr["com_err_final_along_spin_mm"], tr["com_err_final_across_spin_mm"]) \
        == pytest.approx(np.sqrt(21.0), abs=1e-6)
    rw = (t >= 10.0) & (t <= 60.0)
    iw = (t >= 30.0) & (t <= 50.0)
    for k, f in enumerate(FILTERS):
        r = m["rotation"][f]
        np.testing.assert_allclose(r["attitude_err_max_deg"],
                                   np.rad2deg(np.abs(err[f][rw, :3]).max(0)), atol=1e-7)
        np.testing.assert_allclose(r["omega_err_max_deg_s"],
                                   np.rad2deg(np.abs(err[f][rw, 3:6]).max(0)), atol=1e-9)
        est = np.array([r["inertia_ratios"][n] for n in RATIO_NAMES])
        true = np.array([r["inertia_ratios_true"][n] for n in RATIO_NAMES])
        np.testing.assert_allclose(true, err["tt"]["ratios"], atol=1e-12)
        np.testing.assert_allclose(est - true, np.array([0.01, -0.02, 0.003, 0.0, -0.004]) * (k + 1),
                                   atol=1e-9)
        body_true = [r["inertia_ratios_body_true"][n] for n in RATIO_NAMES]
        np.testing.assert_allclose(body_true, [1.3, 1.2, 0.30, 0.25, 0.15], atol=1e-12)
    assert m["timing"]["estimation_s"] == pytest.approx(0.7)
    assert m["paper"]["rotation"]["ukf"]["inertia_ratios"]["Iyy"] == pytest.approx(1.29)


def test_eclipse_metrics_split_the_errors_at_the_shadow(tmp_path, small):
    """An eclipse at 30-45 s in the fake run's truth: the filters' and the KF's error RMS
    over the sunlit and eclipse frames are those of the injected errors there."""
    import dataclasses

    scn, truth = small
    ecl = (truth.t >= 30.0) & (truth.t <= 45.0)
    truth_e = dataclasses.replace(truth, eclipse=ecl)
    err = make_fake_run(tmp_path, scn, truth_e)
    m = evaluate_run(tmp_path)
    e = m["eclipse"]
    assert e["intervals_s"] == [[30.0, 45.0]] and e["n_frames"] == int(ecl.sum())
    rot_win = (truth.t >= 10.0) & (truth.t <= 60.0)
    rms = lambda x, sel: np.sqrt(np.mean(np.sum(x[sel] ** 2, axis=1)))
    for phase, sel in (("sunlit", ~ecl), ("eclipse", ecl)):
        b = e[phase]
        assert b["n_frames_rotation_window"] == int((sel & rot_win).sum())
        assert b["features_per_frame"] == pytest.approx(6.0)
        for f in FILTERS:
            att = err[f][:, :3]
            assert b[f]["attitude_err_rms_deg"] == pytest.approx(
                np.rad2deg(rms(att, sel & rot_win)), rel=1e-6)
            np.testing.assert_allclose(b[f]["attitude_err_max_deg"],
                                       np.rad2deg(np.abs(att[sel & rot_win]).max(axis=0)),
                                       rtol=1e-6)
            assert b[f]["omega_err_rms_deg_s"] == pytest.approx(
                np.rad2deg(rms(err[f][:, 3:6], sel & rot_win)), rel=1e-6)
        kf = sel & (truth.t >= 5.0)
        assert b["kf"]["position_err_rms_mm"] == pytest.approx(1e3 * rms(err["pos"], kf), rel=1e-6)
        assert b["kf"]["com_err_rms_mm"] == pytest.approx(1e3 * rms(err["b"], kf), rel=1e-6)
    # the report's section: one row per phase
    from pipeline.report import write_report
    write_json(tmp_path / "metrics.json", m)
    text = write_report(tmp_path, metrics=m).read_text()
    assert "## Eclipse" in text and "shadow at 30–45 s" in text
    ukf = e["eclipse"]["ukf"]["attitude_err_rms_deg"]
    assert f"| eclipse | {e['eclipse']['n_frames_rotation_window']} | 6 | {ukf:.3g} |" in text
    # no eclipse, no block and no section
    make_fake_run(tmp_path / "sunlit", scn, truth)
    m = evaluate_run(tmp_path / "sunlit")
    assert "eclipse" not in m
    write_json(tmp_path / "sunlit" / "metrics.json", m)
    assert "## Eclipse" not in write_report(tmp_path / "sunlit", metrics=m).read_text()


def test_converged_time_definition():
    t = np.arange(10.0)
    e = np.zeros((10, 3))
    e[3, 1] = 0.02          # last excursion at t = 3 s
    assert converged_time(t, [e], [0.01]) == pytest.approx(4.0)
    e[9, 0] = 0.02          # outside at the end: never converged
    assert converged_time(t, [e], [0.01]) is None


def test_nees_of_consistent_fake_inside_chi2_band(tmp_path, small):
    scn, truth = small
    make_fake_run(tmp_path / "ok", scn, truth, rng=np.random.default_rng(7))
    m = evaluate_run(tmp_path / "ok")
    n_kf = int(np.sum(truth.t >= 5.0))
    n_rot = int(np.sum((truth.t >= 10.0) & (truth.t <= 60.0)))
    lo, hi = chi2_band(9, n_kf)
    assert lo <= m["translation"]["nees_mean"] <= hi
    lo, hi = chi2_band(11, n_rot)
    for f in FILTERS:
        assert lo <= m["rotation"][f]["nees_mean"] <= hi
    # errors twice as large as stated: NEES ≈ 4 × dof, far outside the band
    make_fake_run(tmp_path / "bad", scn, truth, rng=np.random.default_rng(7), scale=2.0)
    m = evaluate_run(tmp_path / "bad")
    assert m["rotation"]["ukf"]["nees_mean"] > 2.0 * hi


SHADOW_ID, OFF_SURFACE_ID = 200, 300
WRONG_DEPTH = (3, 5)                   # (frame, Table 2 id) of the wrong-depth stereo match


def _fake_rendered(tmp_path: Path, scn, truth: Truth):
    """A synthetic fake turned into a 'rendered' one: labels.json + measurements.csv.

    Tracks 101…106 are the Table 2 corners with a known pixel offset (0.2 px) and a known
    3-D error ±[1, 2, 3] mm in cam (sign alternating with the frame, σ = 1, 2, 3 mm); at
    WRONG_DEPTH the right pixel sits on corner 6 and the point is 3 % too far (a wrong-depth
    stereo match).  Two unlabelled tracks (pixels 100 px off every corner): SHADOW_ID slides
    over the -y face (on the surface, ±15 cm, never within 1.6 cm of its mean) and
    OFF_SURFACE_ID is body-fixed 20 cm in front of corner 4.  Returns the row count.
    """
    make_fake_run(tmp_path, scn, truth, frame_ids=(101, 102, 103))
    rig = StereoRig.from_config(scn.camera)
    feats = scn.target.feature_positions()
    ids = sorted(feats)
    P = np.array([feats[i] for i in ids])
    mesh = target_surface(scn)
    frames, rows = [], []
    for k in range(len(truth)):
        p_cam = P @ truth.R_cam_from_body[k].T + truth.p_com_cam[k]
        uvl, _ = rig.project(p_cam, "left")
        uvr, _ = rig.project(p_cam, "right")
        # the layout pipeline.render_run writes; corner 6 is never lit, none in eclipse
        frames.append({"frame": k, "t_s": float(truth.t[k]),
                       "lit": {str(i): i != 6 and not truth.eclipse[k] for i in ids},
                       "cameras": {side: {"corners": [
                           {"id": i, "uv_px": uv[j].tolist(), "visible": True,
                            "in_image": True, "facing": True, "unoccluded": True}
                           for j, i in enumerate(ids)]} for side, uv in (("left", uvl),
                                                                         ("right", uvr))}})
        e = (-1.0) ** k * np.array([1e-3, 2e-3, 3e-3])
        cov = [1e-6, 0, 0, 4e-6, 0, 9e-6]
        for j, i in enumerate(ids):
            ur = uvr[j] + [0.2, 0.0]
            p = p_cam[j] + e
            if (k, i) == WRONG_DEPTH:
                ur = uvr[ids.index(6)]
                p = 1.03 * p_cam[j] + e
            rows.append([truth.t[k], k, 100 + i, *(uvl[j] + [0.2, 0.0]), *ur, *p, *cov])
        s = 0.15 * ((k % 10) - 4.5) / 4.5
        shadow = mesh.nearest.on_surface((feats[1] + [s, 0.0, 0.0])[None])[0][0]
        for tid, pb in ((SHADOW_ID, shadow), (OFF_SURFACE_ID, feats[4] + [0.0, -0.2, 0.0])):
            pc = truth.R_cam_from_body[k] @ pb + truth.p_com_cam[k]
            ul, _ = rig.project(pc[None], "left")
            ur, _ = rig.project(pc[None], "right")
            rows.append([truth.t[k], k, tid, *(ul[0] + [100.0, 0.0]), *(ur[0] + [100.0, 0.0]),
                         *(pc + e), *cov])
    # the map as a tracker starting on frame 0 built it: Σf,0 on that frame's rows of
    # 101-103, whose common error +e puts its origin R_body_from_cam e off corner 1 (the
    # axes are exact); the fake's b estimates follow their frame
    d = R_FEAT0_FROM_BODY_123 @ truth.R_cam_from_body[0].T @ np.array([1e-3, 2e-3, 3e-3])
    p1 = feats[1]
    write_json(tmp_path / "feature_map.json", {
        "frame_ids": [101, 102, 103], "assumed_com_feat0_m": ASSUMED_COM_FEAT0_M.tolist(),
        "feat0_t_s": float(truth.t[0]),
        "points_feat0_m": {str(100 + i): (R_FEAT0_FROM_BODY_123 @ (feats[i] - p1) - d).tolist()
                           for i in ids}, "reframes": []})
    est = read_csv(tmp_path / "estimates.csv")
    for a, da in zip("xyz", d):
        est[f"kf_b_{a}"] = est[f"kf_b_{a}"] + da
    write_csv(tmp_path / "estimates.csv", list(est), np.column_stack(list(est.values())))
    write_json(tmp_path / "labels.json", {"model": {"corners": [
        {"id": i, "kind": "window" if i == 6 else "corner", "position_body_m": feats[i].tolist()}
        for i in ids]},
        "frames": frames})
    cols = ["t", "frame", "id", "u_left", "v_left", "u_right", "v_right", "x_cam", "y_cam",
            "z_cam", "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz"]
    write_csv(tmp_path / "measurements.csv", cols, np.array(rows))
    return len(rows)


def test_front_end_metrics_and_association(tmp_path, small):
    scn, truth = small
    n = len(truth)
    n_rows = _fake_rendered(tmp_path, scn, truth)
    assert n_rows == 8 * n
    m = evaluate_run(tmp_path)
    assert m["mode"] == "rendered"
    fe = m["front_end"]
    # label-based figures: the 6 corner tracks less the wrong-depth row
    assert fe["pixel_err_rms_px"] == pytest.approx(0.2, abs=1e-6)
    # the offset is the same in every frame: all of it constant along the tracks
    assert fe["pixel_err_track_offset_rms_px"] == pytest.approx(0.2, abs=1e-6)
    assert fe["pixel_err_about_track_rms_px"] == pytest.approx(0.0, abs=1e-6)
    assert fe["pixel_err_split_row_share"] == pytest.approx(1.0)
    assert fe["match_rate"] == pytest.approx(1.0 - 1.0 / (6 * n), abs=1e-12)
    assert fe["unlabelled_point_rate"] == pytest.approx((2 * n + 1) / n_rows, abs=1e-12)
    assert fe["triangulation_err_rms_mm"] == pytest.approx(np.sqrt(14.0), abs=1e-6)
    # per-point NEES: (1² + 2² + 3²)/σ² with σ² = 1, 4, 9 mm² -> 3 exactly
    assert fe["triangulation_nees_mean"] == pytest.approx(3.0, abs=1e-6)
    # label-free false matches: the wrong-depth row (not rigid), every shadow row (not
    # rigid, its track has no physical point) and every off-surface row (body-fixed, 20 cm
    # off the mesh); the body-fixed corner rows are all true
    assert fe["n_false_matches"] == 2 * n + 1
    assert fe["false_match_rate"] == pytest.approx((2 * n + 1) / n_rows, abs=1e-12)
    assert fe["n_not_rigid"] == n + 1
    assert fe["n_off_surface"] == 2 * n
    assert fe["n_off_surface_tracks"] == 2
    # every true row lies within |e| = √14 mm of the surface; the off-surface track's rows
    # 200 ± 3.7 mm, the wrong-depth row ≤ 0.3 m: RMS over all 8n rows in [69.4, 72.7] mm
    assert 0.0 <= fe["surface_distance_rms_true_mm"] <= np.sqrt(14.0) + 1e-6
    assert 69.0 <= fe["surface_distance_rms_mm"] <= 73.0
    assert fe["frames_with_fewer_than_3_features"] == 0
    assert fe["track_lengths"]["max"] == n
    assert fe["lighting"]["unlit"]["n_correct_points"] == n          # corner 6
    assert fe["lighting"]["lit"]["n_correct_points"] == 5 * n - 1
    assert fe["lighting"]["unlit"]["match_rate"] == pytest.approx(1.0, abs=1e-12)
    assert fe["lighting"]["self_shadow"] == fe["lighting"]["unlit"]     # no eclipse
    # by phase: the windows tile the run, and their rows and false rows add up
    win = fe["windows"]
    assert 1 <= len(win) <= 12 and win[0]["t0_s"] == pytest.approx(truth.t[0])
    assert sum(w["n_frames"] for w in win) == n
    rows = np.array([w["points_per_frame"] * w["n_frames"] for w in win])
    assert rows.sum() == pytest.approx(n_rows)
    assert sum(r * w["false_match_rate"] for r, w in zip(rows, win)) == pytest.approx(2 * n + 1)
    assert all(w["pixel_err_rms_px"] == pytest.approx(0.2, abs=1e-6) for w in win)
    assert all(w["frames_with_fewer_than_3_features"] == 0 for w in win)
    # by kind of corner (corner 6 is labelled a window): counts, errors, shares of the
    # mean square (equal errors: shares as the counts)
    bk = fe["by_kind"]
    assert set(bk) == {"corner", "window"}
    assert bk["window"]["n_correct_points"] == n and bk["corner"]["n_correct_points"] == 5 * n - 1
    for b in bk.values():
        assert b["pixel_err_rms_px"] == pytest.approx(0.2, abs=1e-6)
        assert b["pixel_err_median_px"] == pytest.approx(0.2, abs=1e-6)
    assert bk["window"]["mean_square_share"] == pytest.approx(n / (6 * n - 1), rel=1e-6)
    assert sum(b["mean_square_share"] for b in bk.values()) == pytest.approx(1.0)
    # Σf,0 as built on frame 0 from its measured rows of 101-103 (no labels, no fit): the
    # synthetic axes exactly, the origin where the fake's map put it
    np.testing.assert_allclose(m["frame"]["R_feat0_from_body"], R_FEAT0_FROM_BODY_123,
                               atol=1e-12)
    np.testing.assert_allclose(m["translation"]["com_err_mm"], [1.0, 4.0, 2.0], atol=1e-9)
    # the map (true coordinates) stands in the same axes: it has not turned
    assert m["frame"]["map_rotation_err_deg"] < 0.03
    # eq. (17) at the truth: the ±[1, 2, 3] mm cam error is ∓(2, −3, 1) mm in chs ≈ LVLH;
    # the wrong-depth row adds 0.3 m / 6 in one of n frames (≈ 4.5 mm RMS along z_cam)
    res = m["translation"]["eq17_residual_at_truth_rms_mm"]
    assert res[0] == pytest.approx(2.0, abs=0.05) and res[2] == pytest.approx(1.0, abs=0.05)
    assert m["feature_map"]["point_err_max_mm"] == pytest.approx(0.0, abs=0.5)


def test_corner_error_splits_into_a_track_offset_and_the_frame_to_frame_rest():
    """Track 1: a constant (0.3, 0.4) px offset; track 2: ±0.1 px about its vertex, frame by
    frame; track 3 has too few rows to split.  The squares add up to the mean square."""
    from pipeline.evaluate import Labels, _pixel_err_rms, _pixel_err_split
    frames = np.repeat(np.arange(10), 2)
    ids = np.tile([1, 2], 10)
    frames, ids = np.concatenate([frames, [0, 1, 2]]), np.concatenate([ids, [3, 3, 3]])
    R = len(ids)
    uv_true = np.column_stack([100.0 + ids, 50.0 + frames])
    err = np.zeros((R, 2))
    err[ids == 1] = [0.3, 0.4]
    err[ids == 2, 0] = np.where(frames[ids == 2] % 2 == 0, 0.1, -0.1)
    err[ids == 3] = [2.0, 0.0]
    meas = {"id": ids.astype(float), "frame": frames.astype(float),
            "u_left": uv_true[:, 0] + err[:, 0], "v_left": uv_true[:, 1] + err[:, 1],
            "u_right": uv_true[:, 0] - 20.0 + err[:, 0], "v_right": uv_true[:, 1] + err[:, 1]}
    labels = Labels(frame=frames, corner=ids, p_body=np.zeros((R, 3)), uv_left=uv_true,
                    uv_right=uv_true - [20.0, 0.0], vis_left=np.ones(R, bool),
                    vis_right=np.ones(R, bool), lit=np.ones(R, bool))
    assoc = {"label_row": np.arange(R), "dist_left": np.linalg.norm(err, axis=1),
             "dist_right": np.linalg.norm(err, axis=1)}
    rows = np.ones(R, bool)
    s = _pixel_err_split(meas, labels, assoc, rows)
    assert s["pixel_err_track_offset_rms_px"] == pytest.approx(np.sqrt(0.25 / 2), rel=1e-9)
    assert s["pixel_err_about_track_rms_px"] == pytest.approx(np.sqrt(0.01 / 2), rel=1e-9)
    assert s["pixel_err_split_row_share"] == pytest.approx(20 / 23)
    split = rows & (ids != 3)
    assert np.hypot(s["pixel_err_track_offset_rms_px"], s["pixel_err_about_track_rms_px"]) \
        == pytest.approx(_pixel_err_rms(assoc, split), rel=1e-9)
    none = _pixel_err_split(meas, labels, assoc, ids == 3)
    assert none["pixel_err_track_offset_rms_px"] is None and none["pixel_err_split_row_share"] == 0.0


def test_each_phase_splits_its_corner_error_within_the_phase():
    """A track off its vertex by (0.3, 0.4) px for 5 s and by the opposite for the next 5 s:
    over the whole run all of it moves (a zero mean), within each 5 s phase all of it is
    constant.  The phase table takes the split over each phase's labelled rows only: a
    second track, 2 px off but not labelled, stays out of it."""
    from pipeline.evaluate import Labels, _front_end_windows, _pixel_err_split
    frames = np.concatenate([np.arange(20), np.arange(10)])
    ids = np.repeat([1.0, 2.0], [20, 10])
    t = 0.5 * np.arange(20)
    R = len(frames)
    err = np.where((frames < 10)[:, None], [0.3, 0.4], [-0.3, -0.4])
    err[ids == 2] = [2.0, 0.0]
    good = ids == 1
    uv_true = np.column_stack([100.0 + frames, np.full(R, 50.0)])
    meas = {"id": ids, "frame": frames.astype(float),
            "u_left": uv_true[:, 0] + err[:, 0], "v_left": uv_true[:, 1] + err[:, 1],
            "u_right": uv_true[:, 0] - 20.0 + err[:, 0], "v_right": uv_true[:, 1] + err[:, 1]}
    labels = Labels(frame=frames, corner=np.ones(R, int), p_body=np.zeros((R, 3)),
                    uv_left=uv_true, uv_right=uv_true - [20.0, 0.0], vis_left=np.ones(R, bool),
                    vis_right=np.ones(R, bool), lit=np.ones(R, bool))
    d = np.linalg.norm(err, axis=1)
    assoc = {"label_row": np.arange(R), "dist_left": d, "dist_right": d}
    split = lambda rows: _pixel_err_split(meas, labels, assoc, rows)
    whole = split(good)
    assert whole["pixel_err_track_offset_rms_px"] == pytest.approx(0.0, abs=1e-12)
    assert whole["pixel_err_about_track_rms_px"] == pytest.approx(0.5, rel=1e-9)
    no = np.zeros(R, bool)
    win = _front_end_windows(t, frames, good, no, no, np.ones(20), assoc, split)
    assert [(w["t0_s"], w["n_frames"]) for w in win] == [(0.0, 10), (5.0, 10)]
    for w in win:
        assert w["pixel_err_rms_px"] == pytest.approx(0.5, rel=1e-9)
        assert w["pixel_err_track_offset_rms_px"] == pytest.approx(0.5, rel=1e-9)
        assert w["pixel_err_about_track_rms_px"] == pytest.approx(0.0, abs=1e-12)
        assert w["pixel_err_split_row_share"] == pytest.approx(1.0)


def _write_glints(run_dir: Path, scn, truth: Truth, corner_id: int, offset_px: float,
                  face: bool = False):
    """glints.npz for the fake rendered run: a glint pixel ``offset_px`` to the right of
    Table 2 corner ``corner_id`` in every left image it lies in, none in the right images
    (``face``: a pixel of a face in saturation there instead, and no glints); a saturated
    fraction of 0.01 k in frame k's right image.  Returns the frames with one."""
    from pipeline.frontend.config import FrontEndConfig
    from pipeline.frontend.detect import GLINT_CELL_PX
    from pipeline.rendered import write_glints

    rig = StereoRig.from_config(scn.camera)
    c = FrontEndConfig().win(GLINT_CELL_PX, rig.width)
    p = scn.target.feature_positions()[corner_id]
    shape = (-(-rig.height // c), -(-rig.width // c))
    glints, faces, frames = [], [], []
    none = np.packbits(np.zeros(shape, bool), axis=1)
    for k in range(len(truth)):
        uv, _ = rig.project((truth.R_cam_from_body[k] @ p + truth.p_com_cam[k])[None], "left")
        u, v = np.rint(uv[0] + [offset_px, 0.0]).astype(int)
        left = np.zeros(shape, bool)
        if 0 <= u < rig.width and 0 <= v < rig.height:
            left[v // c, u // c] = True
            frames.append(k)
        cells = [np.packbits(left, axis=1), none]
        glints.append((k, [none, none] if face else cells))
        faces.append(cells if face else [none, none])
    clipped = [[0.0, 0.01 * k] for k in range(len(truth))]
    write_glints(run_dir / "glints.npz", glints, c, (rig.height, rig.width), faces, clipped)
    return frames


def test_glint_cells_small_saturated_blobs_only():
    """glint_cells: the cells (3 px at 512 px width) holding a pixel of a small saturated
    region of the raw image, glint_mask's rule; a face in saturation holds none."""
    from pipeline.frontend.config import FrontEndConfig
    from pipeline.frontend.detect import glint_cells, glint_mask

    cfg = FrontEndConfig()
    img = np.zeros((512, 512), np.uint16)
    img[99:102, 99:104] = 4095                               # a 3 x 5 glint
    img[200, 300] = 4095                                     # a one-pixel firefly
    img[300:500, 300:500] = 4095                             # a face in saturation
    img[50, 50] = 4000                                       # below 98 % of full scale
    cells = glint_cells(img, 4095.0, cfg)
    assert cells.shape == (171, 171)
    assert sorted(zip(*np.nonzero(cells))) == [(33, 33), (33, 34), (66, 100)]
    mask = glint_mask(img / 4095.0, cfg)
    assert mask.sum() == 16 and not mask[400, 400]
    big = np.zeros((2048, 2048), np.uint16)
    big[1000, 1000] = 4095
    assert glint_cells(big, 4095.0, cfg).shape == (171, 171)        # 12 px cells at 2048²
    assert np.flatnonzero(glint_cells(big, 4095.0, cfg).ravel()).tolist() == [83 * 171 + 83]


def test_saturation_cells_tell_glints_from_saturated_faces():
    """saturation_cells: glint cells as glint_cells, the cells of larger saturated regions
    (faces in saturation) apart, and the image's saturated fraction."""
    from pipeline.frontend.config import FrontEndConfig
    from pipeline.frontend.detect import glint_cells, saturation_cells

    cfg = FrontEndConfig()
    img = np.zeros((512, 512), np.uint16)
    img[99:102, 99:104] = 4095                               # a 3 x 5 glint
    img[300:321, 300:320] = 4095                             # 420 px: more than a glint
    img[400:420, 400:420] = 4095                             # 400 px: still a glint
    img[50, 50] = 4000                                       # below 98 % of full scale
    glint, face, frac = saturation_cells(img, 4095.0, cfg)
    np.testing.assert_array_equal(glint, glint_cells(img, 4095.0, cfg))
    assert sorted(zip(*np.nonzero(glint))) == [(33, 33), (33, 34)] + [
        (r, c) for r in range(133, 140) for c in range(133, 140)]
    assert sorted(set(zip(*np.nonzero(face)))) == [(r, c) for r in range(100, 107)
                                                   for c in range(100, 107)]
    assert frac == pytest.approx((15 + 420 + 400) / 512 ** 2)
    g0, f0, x0 = saturation_cells(np.zeros((64, 64), np.uint16), 4095.0, cfg)
    assert not g0.any() and not f0.any() and x0 == 0.0


def test_saturated_fraction_by_frame(tmp_path):
    """saturated_fraction: over all images, the largest one's and the time of its frame (the
    file's frames, not its rows); None without the record or with a frame the run lacks."""
    from types import SimpleNamespace

    from pipeline.evaluate import saturated_fraction
    from pipeline.rendered import write_glints

    run = SimpleNamespace(run_dir=tmp_path, truth={"t": np.array([0.0, 0.1, 0.2, 0.3])})
    assert saturated_fraction(run) is None
    cells = [np.packbits(np.zeros((4, 4), bool), axis=1)] * 2
    write_glints(tmp_path / "glints.npz", [(3, cells), (1, cells)], 3, (12, 12))
    assert saturated_fraction(run) is None                    # written before the record
    write_glints(tmp_path / "glints.npz", [(3, cells), (1, cells)], 3, (12, 12),
                 clipped=[[0.1, 0.0], [0.05, 0.3]])
    sat = saturated_fraction(run)
    assert sat["mean"] == pytest.approx(0.1125) and sat["max"] == pytest.approx(0.3)
    assert sat["t_max_s"] == pytest.approx(0.1)
    write_glints(tmp_path / "glints.npz", [(4, cells)], 3, (12, 12), clipped=[[0.1, 0.0]])
    assert saturated_fraction(run) is None                    # no frame 4 in this run


def test_near_glint_neighbouring_cells(tmp_path):
    """near_glint: a glint in the point's cell or a neighbouring one, in that frame and
    camera; no glints.npz: None."""
    from types import SimpleNamespace

    from pipeline.evaluate import near_glint
    from pipeline.rendered import write_glints

    run = SimpleNamespace(run_dir=tmp_path)
    q = [(np.array([0]), np.array([[100.0, 100.0]]), "left")]
    assert near_glint(run, q) is None
    grid = np.zeros((171, 171), bool)
    grid[33, 33] = True                                       # pixels 99..101 in u and v
    none = np.zeros_like(grid)
    write_glints(tmp_path / "glints.npz",
                 [(0, [np.packbits(grid, axis=1), np.packbits(none, axis=1)]),
                  (1, [np.packbits(none, axis=1), np.packbits(grid, axis=1)])], 3, (512, 512))
    uv = np.array([[100.0, 100.0], [104.9, 96.0], [105.0, 100.0], [95.9, 100.0],
                   [np.nan, np.nan], [-3e4, 100.0]])
    f = np.zeros(len(uv), int)
    left, right, other = near_glint(run, [(f, uv, "left"), (f, uv, "right"),
                                          (f + 1, uv, "right")])
    assert left.tolist() == [True, True, False, False, False, False]
    assert not right.any() and other.tolist() == left.tolist()
    # a frame the file lacks, or a file of another image size: no figure, not a wrong one
    assert near_glint(run, [(np.array([0, 2]), uv[:2], "left")]) is None
    write_json(tmp_path / "camera.json", {"width": 512, "height": 512})
    assert near_glint(run, q) is not None
    write_json(tmp_path / "camera.json", {"width": 1024, "height": 1024})
    assert near_glint(run, q) is None
    # a file written before it held saturated faces: no face figure
    write_json(tmp_path / "camera.json", {"width": 512, "height": 512})
    assert near_glint(run, q, what="face") is None
    write_glints(tmp_path / "glints.npz", [(0, [np.packbits(none, axis=1)] * 2)], 3,
                 (512, 512), faces=[[np.packbits(grid, axis=1), np.packbits(none, axis=1)]])
    face, = near_glint(run, [(f, uv, "left")], what="face")
    assert face.tolist() == left.tolist() and not near_glint(run, q)[0].any()


def test_front_end_lighting_near_glint(tmp_path, small):
    """The fake rendered run with a glint 2 px beside corner 2 in every left image: its
    rows (and only those) are near a glint, with their pixel error, match and false rate."""
    scn, truth = small
    n = len(truth)
    n_rows = _fake_rendered(tmp_path, scn, truth)
    g = len(_write_glints(tmp_path, scn, truth, corner_id=2, offset_px=2.0))
    assert 0.3 * n < g < n                     # corner 2 leaves the 2048² image at times
    m = evaluate_run(tmp_path)
    light = m["front_end"]["lighting"]
    near, away = light["near_glint"], light["away_from_glint"]
    assert near["n_points"] == g and near["n_correct_points"] == g
    assert near["pixel_err_rms_px"] == pytest.approx(0.2, abs=1e-6)
    assert near["match_rate"] == pytest.approx(1.0) and near["false_match_rate"] == 0.0
    assert away["n_points"] == n_rows - g and away["n_correct_points"] == 6 * n - 1 - g
    assert away["false_match_rate"] == pytest.approx((2 * n + 1) / (n_rows - g))
    assert light["eclipse_frames"]["n_points"] == 0                    # no eclipse in 60 s
    assert light["near_saturated_face"]["n_points"] == 0            # none written there
    assert light["away_from_saturated_face"]["n_points"] == n_rows
    from pipeline.report import write_report
    write_json(tmp_path / "metrics.json", m)
    text = write_report(tmp_path, metrics=m).read_text()
    assert ("- Glints: a corner with a glint near it (within one to two coarse corner "
            "windows) is matched 100.0 % of the time against "
            f"{100 * away['match_rate']:.1f} % away from glints, at 0.2 px RMS") in text
    assert "- Eclipse:" not in text
    assert "- Saturated faces:" not in text               # no corner near one to compare


def test_front_end_lighting_near_a_saturated_face(tmp_path, small):
    """The same with a face in saturation 2 px beside corner 2 instead of a glint: its rows
    are near a saturated face and near no glint, and the report says what it costs and how
    much of the images the sensor clipped."""
    scn, truth = small
    n = len(truth)
    n_rows = _fake_rendered(tmp_path, scn, truth)
    g = len(_write_glints(tmp_path, scn, truth, corner_id=2, offset_px=2.0, face=True))
    m = evaluate_run(tmp_path)
    light = m["front_end"]["lighting"]
    near, away = light["near_saturated_face"], light["away_from_saturated_face"]
    assert near["n_points"] == g and near["n_correct_points"] == g
    assert near["pixel_err_rms_px"] == pytest.approx(0.2, abs=1e-6)
    assert away["n_points"] == n_rows - g and away["n_correct_points"] == 6 * n - 1 - g
    assert light["near_glint"]["n_points"] == 0
    sat = m["front_end"]["saturated_fraction"]
    assert sat["max"] == pytest.approx(0.01 * (n - 1))
    assert sat["mean"] == pytest.approx(0.0025 * (n - 1))     # left images: none
    assert sat["t_max_s"] == pytest.approx(truth.t[-1])
    # per phase: the share of its frames' pixels clipped, 0.005 k on average in frame k
    win = m["front_end"]["windows"]
    assert len(win) > 1
    w0 = win[0]
    k0 = np.flatnonzero((truth.t >= w0["t0_s"] - 1e-9) & (truth.t < w0["t1_s"] - 1e-9))
    assert len(k0) == w0["n_frames"]
    assert w0["saturated_fraction"] == pytest.approx(0.005 * k0.mean())
    assert win[-1]["saturated_fraction"] > w0["saturated_fraction"]
    from pipeline.report import write_report
    write_json(tmp_path / "metrics.json", m)
    text = write_report(tmp_path, metrics=m).read_text()
    assert ("- Saturated faces: a corner with a face in saturation near it (a saturated "
            "region larger than a glint, within one to two coarse corner windows) is matched "
            f"100.0 % of the time against {100 * away['match_rate']:.1f} % away from them, at "
            "0.2 px RMS") in text
    assert (f"- Saturation: the sensor clipped {100 * sat['mean']:.1f} % of the pixels over "
            f"all images, at most {100 * sat['max']:.1f} % of one (t = {truth.t[-1]:.3g} s)."
            ) in text
    short, clip = w0["frames_with_fewer_than_3_features"], 100 * w0["saturated_fraction"]
    assert f"| {short} | {clip:.1f} % |" in text                   # the phase table's last column
    # a glints.npz written before it held saturated faces: those figures left out, said so
    from pipeline.evaluate import load_run
    from pipeline.rendered import write_glints
    with np.load(tmp_path / "glints.npz") as z:
        old = [(int(k), [z["left"][j], z["right"][j]]) for j, k in enumerate(z["frames"])]
        cell, shape = int(z["cell_px"]), tuple(z["image_shape"])
    write_glints(tmp_path / "glints.npz", old, cell, shape)
    m = evaluate_run(tmp_path)
    assert "near_saturated_face" not in m["front_end"]["lighting"]
    assert "near_glint" in m["front_end"]["lighting"]
    assert m["front_end"]["saturated_fraction"] is None
    assert all(w["saturated_fraction"] is None for w in m["front_end"]["windows"])
    assert any("glints.npz holds no saturated faces" in w for w in load_run(tmp_path).warnings)


def test_front_end_exposure_from_labels(tmp_path, small):
    """labels.json's per-frame exposure (a camera setting the renderer records): the run's
    median, shortest and longest and when, each phase's median, and the report's line and
    column; a fixed exposure is said to be fixed, a file without it gives none, and a value
    that is no exposure is the file's error."""
    import json

    from pipeline.evaluate import load_run
    from pipeline.io import RunFileError, read_json
    from pipeline.report import write_report

    def phase_rows(text):
        table = text.split("By phase of the run:")[1].split("\n\n")[1].splitlines()
        return [[c.strip() for c in r.strip("|").split("|")] for r in table]

    scn, truth = small
    n = len(truth)
    _fake_rendered(tmp_path, scn, truth)
    m = evaluate_run(tmp_path)
    assert m["front_end"]["exposure_s"] is None
    assert all(w["exposure_s"] is None for w in m["front_end"]["windows"])
    labels = read_json(tmp_path / "labels.json")
    exp = np.where(np.arange(n) < n // 2, 2e-4, 5e-5)          # a face turns in at mid-run
    exp[n - 3] = 3.5e-5
    for fr in labels["frames"]:
        fr["exposure_s"] = float(exp[fr["frame"]])
    labels["frames"][1].pop("exposure_s")                      # a frame without the record
    exp[labels["frames"][1]["frame"]] = np.nan
    write_json(tmp_path / "labels.json", labels)
    m = evaluate_run(tmp_path)
    e = m["front_end"]["exposure_s"]
    assert e["min"] == pytest.approx(3.5e-5) and e["max"] == pytest.approx(2e-4)
    assert e["median"] == pytest.approx(np.nanmedian(exp)) and e["n_frames"] == n - 1
    assert e["t_min_s"] == pytest.approx(truth.t[n - 3]) and e["auto"] is False
    win = m["front_end"]["windows"]
    assert win[0]["exposure_s"] == pytest.approx(2e-4)
    assert win[-1]["exposure_s"] == pytest.approx(5e-5)
    write_json(tmp_path / "metrics.json", m)
    text = write_report(tmp_path, metrics=m).read_text()
    assert (f"- Exposure: 35 µs to 200 µs (median {1e6 * np.nanmedian(exp):.3g} µs), "
            f"shortest at t = {truth.t[n - 3]:.3g} s") in text
    rows = phase_rows(text)                      # header, rule, one row per window
    assert rows[0][-1] == "exposure" and len(rows) == len(win) + 2
    assert all(len(r) == len(rows[0]) for r in rows)
    assert rows[2][-1] == "200 µs" and rows[-1][-1] == "50 µs"
    for fr in labels["frames"]:
        fr["exposure_s"] = 2e-4
    write_json(tmp_path / "labels.json", labels)
    m = evaluate_run(tmp_path)
    e = m["front_end"]["exposure_s"]
    assert e["min"] == e["max"] == e["median"] == 2e-4 and e["n_frames"] == n
    assert all(w["exposure_s"] == 2e-4 for w in m["front_end"]["windows"])
    text = write_report(tmp_path, metrics=m).read_text()
    assert "- Exposure: fixed at 200 µs." in text
    m["front_end"]["exposure_s"]["auto"] = True        # an auto-exposure that never moved
    text = write_report(tmp_path, metrics=m).read_text()
    assert "- Exposure: auto-exposure, at 200 µs in every frame." in text
    for bad in (float("nan"), 0.0, True, "2e-4"):
        labels["frames"][2]["exposure_s"] = bad
        (tmp_path / "labels.json").write_text(json.dumps(labels))   # NaN as JSON's NaN
        with pytest.raises(RunFileError, match="labels.json.*exposure_s"):
            load_run(tmp_path)


def test_front_end_lighting_in_eclipse_frames(tmp_path, small):
    """An eclipse at 30-45 s in the fake rendered run's truth: its frames' rows (labelled or
    not) make the eclipse figures, and self-shadow keeps the unlit corner's sunlit rows."""
    import dataclasses

    scn, truth = small
    ecl = (truth.t >= 30.0) & (truth.t <= 45.0)
    n, n_ecl = len(truth), int(ecl.sum())
    _fake_rendered(tmp_path, scn, dataclasses.replace(truth, eclipse=ecl))
    m = evaluate_run(tmp_path)
    light = m["front_end"]["lighting"]
    e = light["eclipse_frames"]
    assert e["n_points"] == 8 * n_ecl and e["n_correct_points"] == 6 * n_ecl
    # in eclipse frames the shadow track and the off-surface track are the false rows
    assert e["false_match_rate"] == pytest.approx(0.25)
    # corner 6 is never lit, corners 1-5 not in eclipse; self-shadow leaves the eclipse out
    assert light["unlit"]["n_correct_points"] == n + 5 * n_ecl
    assert light["lit"]["n_correct_points"] == 5 * (n - n_ecl) - 1      # less the wrong depth
    assert light["self_shadow"]["n_correct_points"] == n - n_ecl
    # the report says what each costs
    from pipeline.report import write_report
    write_json(tmp_path / "metrics.json", m)
    text = write_report(tmp_path, metrics=m).read_text()
    assert "Which lighting hurts, and how much:" in text
    assert "- Self-shadow: a visible corner the sun does not reach (in a sunlit frame) is " \
           "matched 100.0 % of the time" in text
    assert f"- Eclipse: in the Earth's shadow ({n_ecl} frames, lit by Earthshine only) " \
           f"corners are matched 100.0 % of the time at 0.2 px RMS" in text
    assert "- Glints:" not in text                         # no glints.npz in this run


def test_association_rejects_far_detections(tmp_path, small):
    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    from pipeline.evaluate import load_run
    run = load_run(tmp_path)
    meas = dict(run.meas)
    meas["u_left"] = meas["u_left"] + 5.0          # 5 px off: beyond the 3 px radius
    a = associate_detections(meas, run.labels)
    assert np.all(a["corner_left"] == -1)
    a = associate_detections(run.meas, run.labels)
    assert a["track_map"] == {**{100 + i: i for i in range(1, 7)}, SHADOW_ID: -1,
                              OFF_SURFACE_ID: -1}


def test_track_points_body_fixed_shadow_and_off_surface(tmp_path, small):
    """Per-track truth: the body-fixed corner track is one point, the shadow is none."""
    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    from pipeline.evaluate import load_run
    run = load_run(tmp_path)
    tp = track_points(run)
    body = tp.body_positions()
    assert set(body) == {101, 102, 103, 104, 105, 106}
    feats = scn.target.feature_positions()
    for i in range(1, 7):
        assert np.linalg.norm(body[100 + i] - feats[i]) < 3e-4            # [m]
    j = {int(t): k for k, t in enumerate(tp.track_ids)}
    assert tp.n_rigid[j[SHADOW_ID]] == 0
    assert tp.n_rigid[j[OFF_SURFACE_ID]] == len(truth)                   # body-fixed …
    assert tp.mean_surface_dist[j[OFF_SURFACE_ID]] == pytest.approx(0.2, abs=3e-4)  # … but off
    bad = np.flatnonzero(~tp.rigid & (tp.ids == 105))
    assert bad.tolist() == [np.flatnonzero((tp.ids == 105)
                                           & (run.meas["frame"] == WRONG_DEPTH[0]))[0]]


def test_across_view_offset_counts_a_slide_not_a_depth_error(tmp_path, small):
    """The covariance-free check: a row shifted 5 px across the view is off its track's
    point, the wrong-depth row (3 % too far, along its ray) is not, though the χ² test
    calls it false; the shadow sliding over the face is, the body-fixed off-surface
    track is not."""
    from pipeline.evaluate import across_view_offset_px, load_run
    scn, truth = small
    n_rows = _fake_rendered(tmp_path, scn, truth)
    meas = read_csv(tmp_path / "measurements.csv")
    f_px = StereoRig.from_config(scn.camera, scn.render.resolution_px).focal_px
    moved = int(np.flatnonzero((meas["id"] == 102) & (meas["frame"] == 3))[0])
    meas["x_cam"][moved] += 10.0 * meas["z_cam"][moved] / f_px        # 10 px to the right
    write_csv(tmp_path / "measurements.csv", list(meas), np.column_stack(list(meas.values())))
    run = load_run(tmp_path)
    tp = track_points(run)
    off = across_view_offset_px(run, tp)
    # the corner tracks' ±[1, 2, 3] mm: √5 mm across the view at 9.4 m, f = 7812 px,
    # 1.9 px about the track's median
    lateral = f_px * np.sqrt(5e-6) / 9.393
    corner = (tp.ids >= 101) & (tp.ids <= 106)
    others = corner & (np.arange(n_rows) != moved)
    assert off[others].max() < 1.3 * lateral
    assert 10.0 - 1.3 * lateral < off[moved] < 10.0 + 1.3 * lateral
    # the wrong-depth row: as far off as its track's row of the frame before (same sign
    # of the error, the pose 0.5 s on), the 3 % along its ray not counted
    frame, fid = WRONG_DEPTH
    wrong, before = (np.flatnonzero((tp.ids == 100 + fid) & (run.meas["frame"] == k))[0]
                     for k in (frame, frame - 2))
    assert not tp.rigid[wrong] and abs(off[wrong] - off[before]) < 0.1 * lateral
    assert np.mean(off[tp.ids == SHADOW_ID] > 2.0 * lateral) > 0.8
    assert off[tp.ids == OFF_SURFACE_ID].max() < 1.3 * lateral
    m = evaluate_run(tmp_path)
    fe = m["front_end"]
    want = float(np.mean(off > fe["slide_tol_px"]))
    assert fe["sliding_point_rate"] == pytest.approx(want, abs=1e-12)
    assert fe["sliding_point_rate"] > 0.0
    win = fe["windows"]
    rows = np.array([w["points_per_frame"] * w["n_frames"] for w in win])
    assert sum(r * w["sliding_point_rate"] for r, w in zip(rows, win)) == pytest.approx(
        want * n_rows)
    assert fe["across_view_offset_rms_px"] == pytest.approx(float(np.sqrt(np.mean(off**2))))
    from pipeline.report import _fmt, write_report
    text = write_report(tmp_path, metrics=m).read_text()
    assert (f"| points off their track's point across the view (covariance-free; "
            f"information) | — | {_fmt(want)} |") in text


def test_frame_truth_needs_no_labels(tmp_path, small):
    """A map whose frame ids have no rows (999): Σf,0 truth falls back to the fit of the
    map to the tracks' body points, with a warning — labels and false tracks in the map do
    not move it; every pixel 10 px off its corner leaves the false-match rate alone."""
    scn, truth = small
    n = len(truth)
    n_rows = _fake_rendered(tmp_path, scn, truth)
    fm = json.loads((tmp_path / "feature_map.json").read_text())
    fm["frame_ids"] = [999, 102, 103]             # 999: no such track
    fm["points_feat0_m"][str(OFF_SURFACE_ID)] = [5.0, -3.0, 2.0]   # left out of the fit
    write_json(tmp_path / "feature_map.json", fm)
    meas = read_csv(tmp_path / "measurements.csv")
    meas["u_left"] = meas["u_left"] + 10.0          # every detection 10 px off its corner
    write_csv(tmp_path / "measurements.csv", list(meas), np.column_stack(list(meas.values())))
    m = evaluate_run(tmp_path)
    fe = m["front_end"]
    assert fe["unlabelled_point_rate"] == pytest.approx(1.0, abs=1e-12)
    assert fe["false_match_rate"] == pytest.approx((2 * n + 1) / n_rows, abs=1e-12)
    assert fe["pixel_err_rms_px"] is None
    # the ±e errors average out to ≲ 0.3 mm over a track, ≲ 3e-4 rad over the 1 m baseline
    np.testing.assert_allclose(m["frame"]["R_feat0_from_body"], R_FEAT0_FROM_BODY_123, atol=1e-3)
    np.testing.assert_allclose(m["translation"]["com_err_mm"], [1.0, 4.0, 2.0], atol=0.5)
    assert m["rotation"]["ukf"]["attitude_err_max_deg"] is not None
    assert any("frame 0" in w and "fit of the map instead" in w for w in m["warnings"])


def test_frame_truth_is_the_frame_the_tracker_built(tmp_path, small):
    """The true Σf,0 of a rendered run is the one FeatureFrameTracker built from the rows of
    its first frame (feat0_t_s): every point's first coordinates are its true body point
    in it.  The map's later coordinates (any back end's) do not move it; the map's turn
    against it is reported as map_rotation_err_deg."""
    from estimators.feature_frame import FeatureFrameTracker
    from estimators.stereo_frame import StereoFrame
    from pipeline.evaluate import frame_as_built, load_run

    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    meas = read_csv(tmp_path / "measurements.csv")
    k0 = 4                                       # the tracker starts on frame 4
    rows = np.flatnonzero((meas["frame"] == k0) & (meas["id"] > 100) & (meas["id"] < 107))
    p = np.column_stack([meas[f"{a}_cam"][rows] for a in "xyz"])
    tr = FeatureFrameTracker(method="rigid")
    tr.process(StereoFrame(float(truth.t[k0]), meas["id"][rows].astype(int), p,
                           np.broadcast_to(1e-6 * np.eye(3), (len(rows), 3, 3))))
    fm = json.loads((tmp_path / "feature_map.json").read_text())
    built = tr.to_json(ASSUMED_COM_FEAT0_M)
    assert built["feat0_t_s"] == pytest.approx(truth.t[k0])
    fm.update(frame_ids=built["frame_ids"], feat0_t_s=built["feat0_t_s"],
              points_feat0_m=built["points_feat0_m"])
    write_json(tmp_path / "feature_map.json", fm)
    run = load_run(tmp_path)
    tp = track_points(run)
    R_fb, o_body = frame_as_built(run, tp)
    for i, x in built["points_feat0_m"].items():
        r = np.flatnonzero((tp.ids == int(i)) & (run.meas["frame"] == k0))[0]
        np.testing.assert_allclose(R_fb @ (tp.p_body[r] - o_body), x, atol=1e-12)
    m0 = evaluate_run(tmp_path)
    assert m0["frame"]["map_rotation_err_deg"] < 0.03
    # a map turned by 2° about z (another back end's coordinates): the same Σf,0
    turn = Rotation.from_rotvec(np.deg2rad([0.0, 0.0, 2.0]))
    fm["points_feat0_m"] = {i: turn.apply(x).tolist() for i, x in fm["points_feat0_m"].items()}
    write_json(tmp_path / "feature_map.json", fm)
    m1 = evaluate_run(tmp_path)
    np.testing.assert_array_equal(m1["frame"]["R_feat0_from_body"], m0["frame"]["R_feat0_from_body"])
    assert m1["rotation"]["ukf"] == m0["rotation"]["ukf"]
    assert m1["frame"]["map_rotation_err_deg"] == pytest.approx(2.0, abs=0.03)
    from pipeline.report import write_report
    write_json(tmp_path / "metrics.json", m1)
    text = write_report(tmp_path, metrics=m1).read_text()
    assert (f"the map as a whole stands {m1['frame']['map_rotation_err_deg']:.2f}° off Σf,0 "
            "as its first frame defined it") in text


def test_rendered_without_body_fixed_map_still_evaluates_translation(tmp_path, small):
    """No frame id has rows (Σf,0 cannot be rebuilt) and no mapped id is a body-fixed
    track (no fit either): ρ, ρ̇ and front-end metrics only, no crash."""
    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    fm = json.loads((tmp_path / "feature_map.json").read_text())
    fm["frame_ids"] = [997, 998, 999]
    fm["points_feat0_m"] = {str(SHADOW_ID): [0.0, 0.0, 0.0], str(OFF_SURFACE_ID): [1.0, 0, 0],
                            "101": [0.0, 1.0, 0.0]}
    write_json(tmp_path / "feature_map.json", fm)
    m = evaluate_run(tmp_path)
    assert m["rotation"]["ukf"]["attitude_err_max_deg"] is None
    assert m["translation"]["com_err_mm"] is None
    win = truth.t >= 5.0
    np.testing.assert_allclose(m["translation"]["position_err_max_mm"],
                               np.abs(1e3 * np.column_stack([
                                   2e-3 * np.sin(0.3 * truth.t), 5e-3 * np.cos(0.2 * truth.t),
                                   -3e-3 * np.sin(0.1 * truth.t + 1)]))[win].max(0), atol=1e-6)
    assert any("unavailable" in w for w in m["warnings"])


def test_rendered_run_without_any_feature_still_evaluates(tmp_path, small):
    """The front end saw nothing (tiny images, target out of view): no Σf,0 was ever
    established and measurements.csv holds only its header.  The report still builds:
    ρ, ρ̇ metrics only, a warning, no crash."""
    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    fm = json.loads((tmp_path / "feature_map.json").read_text())
    fm.update(frame_ids=[], points_feat0_m={}, assumed_com_feat0_m=None)
    write_json(tmp_path / "feature_map.json", fm)
    cols = list(read_csv(tmp_path / "measurements.csv"))
    write_csv(tmp_path / "measurements.csv", cols, np.zeros((0, len(cols))))
    m = evaluate_run(tmp_path)
    assert m["rotation"]["ukf"]["attitude_err_max_deg"] is None
    assert m["translation"]["position_err_max_mm"] is not None
    assert any("no feature frame" in w for w in m["warnings"])


def test_front_end_bookkeeping_and_back_end_aliases_reach_metrics_and_report(tmp_path, small):
    """front_end.json (pipeline/rendered.py) lands in metrics.json front_end.bookkeeping and
    in the report; feature_map.json's aliases count as frame.n_reidentified_ids (its loop
    closures as frame.n_loop_closures, its map adjustments as frame.n_map_adjustments) and
    map the aliased rows onto their point for the
    eq. (17) residual."""
    from pipeline.report import write_report
    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    fm = json.loads((tmp_path / "feature_map.json").read_text())
    plain = evaluate_run(tmp_path)["translation"]["eq17_residual_at_truth_rms_mm"]
    # track 105 re-identified as 104's point would be wrong: its residual must change
    write_json(tmp_path / "feature_map.json", {**fm, "aliases": {"105": 104},
                                               "loop_closures": [{"t": 5.0}, {"t": 6.0}],
                                               "map_adjustments": [{"t": 6.0}]})
    write_json(tmp_path / "front_end.json", {"counters": {"new_tracks": 12, "emit_fallback": 3},
                                             "per_pair_s": {"total_s": 0.2}})
    m = evaluate_run(tmp_path)
    assert m["frame"]["n_reidentified_ids"] == 1 and m["frame"]["n_loop_closures"] == 2
    assert m["frame"]["n_map_adjustments"] == 1
    assert m["front_end"]["bookkeeping"]["counters"] == {"new_tracks": 12, "emit_fallback": 3}
    assert m["translation"]["eq17_residual_at_truth_rms_mm"] != plain
    write_json(tmp_path / "metrics.json", m)
    text = write_report(tmp_path, metrics=m).read_text()
    assert "new tracks 12, emit fallback 3" in text
    assert ("ids the back end took for a lost mapped point: 1; loop closures of the map: 2 "
            "(1 of them adjusting the whole map)") in text
    # the phase table: one row per window, the first from 0 s
    assert "By phase of the run" in text
    w0 = m["front_end"]["windows"][0]
    assert f"| 0–{w0['t1_s']:g} | {w0['points_per_frame']:g} |" in text
    from pipeline.report import _fmt       # the window's own split beside its RMS
    assert w0["pixel_err_track_offset_rms_px"] == pytest.approx(0.2, abs=1e-6)
    assert (f"| {_fmt(w0['pixel_err_rms_px'])} | {_fmt(w0['pixel_err_track_offset_rms_px'])} | "
            f"{_fmt(w0['pixel_err_about_track_rms_px'])} |") in text
    # the kind table: one row per kind of model corner, with its share of the mean square
    assert "By kind of model corner" in text
    share = m["front_end"]["by_kind"]["window"]["mean_square_share"]
    assert f"| window | {len(truth)} | 0.2 | 0.2 | {share:.3g} |" in text


def test_running_nanmedian_is_scipys_median_filter_and_leaves_sparse_windows_out():
    """running_nanmedian on evenly spaced samples, all finite, is scipy's median_filter of
    the same width away from the ends; where fewer than a third of a window's samples are
    finite it gives NaN, and elsewhere it takes the median of those that are."""
    from scipy.ndimage import median_filter
    from pipeline.evaluate import running_nanmedian
    rng = np.random.default_rng(4)
    t = np.arange(200) * 0.1
    x = rng.normal(size=(200, 3))
    got = running_nanmedian(x, t, 3.0)                      # ±1.5 s: 31 samples
    want = median_filter(x, size=(31, 1), mode="nearest")
    np.testing.assert_array_equal(got[15:-15], want[15:-15])
    y = x.copy()
    y[50:80] = np.nan                                       # 30 of a window's 31 gone
    y[120:135:2] = np.nan
    got = running_nanmedian(y, t, 3.0)
    assert np.isnan(got[65]).all() and np.isfinite(got[40]).all()
    seg = y[112:143]
    np.testing.assert_array_equal(got[127], np.median(seg[np.isfinite(seg[:, 0])], axis=0))


def _turn_case(tmp_path, fits, n_frames=4):
    """A stand-in run for map_frame_turn: 8 tracks on the corners of a 2 × 1 × 0.5 m box,
    Σf,0 turned and moved against the body, and map_fits.npz from ``fits`` (frame → (ids,
    map coordinates))."""
    from types import SimpleNamespace
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-.5, .5) for z in (-.25, .25)])
    tracks = SimpleNamespace(track_ids=np.arange(10, 18), on_surface=np.ones(8, bool),
                             mean_body=corners)
    run = SimpleNamespace(mode="rendered", meas={"t": np.zeros(1)}, tracks=tracks,
                          run_dir=tmp_path, warnings=[])
    R_fb = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    truth = SimpleNamespace(R_feat0_from_body=R_fb, p_origin_body=np.array([0.1, 0.2, -0.3]))
    s = SimpleNamespace(t=np.arange(n_frames) * 0.1, truth=truth)
    Y = (corners - truth.p_origin_body) @ R_fb.T            # the tracks' true Σf,0 points
    rows = [(k, i, x) for k, (ids, X) in fits.items() for i, x in zip(ids, X)]
    np.savez(tmp_path / "map_fits.npz", frame=np.array([r[0] for r in rows]),
             id=np.array([r[1] for r in rows]), X_feat0_m=np.array([r[2] for r in rows]),
             w=np.ones(len(rows)))
    return run, s, Y


def test_map_frame_turn_finds_the_turn_and_leaves_out_thin_fits_and_a_wrong_point(tmp_path):
    """The turn of a fit whose map coordinates are Σf,0's turned by a known rotation is that
    rotation; a fit of 4 points, one of points on a line, and a frame without a fit give
    NaN; a point 10 cm off (a wrong re-identification) is left out once, so the turn is
    still the true one; a frame outside the run or rows of unequal length are one error
    that names the file."""
    from pipeline.evaluate import map_frame_turn
    from pipeline.io import RunFileError
    turn = np.array([0.004, -0.003, 0.002])
    R = Rotation.from_rotvec(turn)
    ids = np.arange(10, 18)
    _, _, Y = _turn_case(tmp_path, {})                      # Σf,0's true points
    wrong = R.apply(Y) + 0.7                                 # the turn about any centre
    wrong[3] += [0.1, 0.0, 0.0]
    fits = {0: (ids, R.apply(Y) + 0.7), 1: (ids[:4], R.apply(Y[:4])),
            2: (ids, wrong)}
    run, s, Y = _turn_case(tmp_path, fits)
    got = map_frame_turn(run, s)
    np.testing.assert_allclose(got[0], turn, atol=1e-12)
    assert np.isnan(got[1]).all() and np.isnan(got[3]).all()
    np.testing.assert_allclose(got[2], turn, atol=1e-12)
    ids_line = np.array([10, 14, 10, 14, 10])                # 5 rows, two points: a line
    run, s, Y = _turn_case(tmp_path, {0: (ids_line, R.apply(Y[ids_line - 10]))})
    assert np.isnan(map_frame_turn(run, s)).all()
    run, s, Y = _turn_case(tmp_path, {7: (ids, R.apply(Y))})
    with pytest.raises(RunFileError, match=r"map_fits\.npz: frame 7 is outside"):
        map_frame_turn(run, s)
    np.savez(tmp_path / "map_fits.npz", frame=np.zeros(8, int), id=ids,
             X_feat0_m=np.zeros((7, 3)), w=np.ones(8))
    with pytest.raises(RunFileError, match=r"map_fits\.npz: rows of unequal length"):
        map_frame_turn(run, s)
    np.savez(tmp_path / "map_fits.npz", frame=np.zeros(8, int), id=ids, w=np.ones(8))
    assert map_frame_turn(run, s) is None and map_frame_turn(run, s) is None
    assert len(run.warnings) == 1 and "no 'X_feat0_m'" in run.warnings[0]
