"""report.md: every figure the paper reports beside ours, with the reasons they differ.

``build_report(run_dir, compare_to=None)`` evaluates the run (``metrics.json``), draws the
figures (``figures/*.png``) and writes ``report.md``; ``satpose report RUN_DIR`` calls it.
``compare_to`` adds other runs' metrics side by side (a rendered run against its synthetic
sibling, or the paper's fixed noise against the propagated one).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from pipeline.evaluate import (FILTERS, PAPER, RATIO_NAMES, SPLIT_MIN_ROWS, chi2_band,
                               compute_metrics, json_safe, run_series, window_cut_short,
                               window_mask)
from pipeline.estimation import attitude_and_noise
from pipeline.io import RunFileError, read_csv, read_json, write_json, write_text
from pipeline.plots import FIGURES, MAP_TURN_FIGURE, RIGID_FIGURE, make_figures
from scenes.config import Scenario, load_scenario

CAPTIONS = {
    FIGURES[0]: "Fig. 3 — TRIAD attitude-determination error (single frame, tgt axes), "
                "with its mean and mean ± 3 sample σ",
    FIGURES[1]: "Fig. 4 — QUEST attitude-determination error (single frame, tgt axes), "
                "with its mean and mean ± 3 sample σ",
    RIGID_FIGURE: "Rigid-fit attitude-determination error: the measurement the filters take "
                  "in this run (single frame, tgt axes)",
    MAP_TURN_FIGURE: "The rotation of the map frame each rigid fit measured in against Σf,0 "
                     "(truth, per frame), beside the UKF's attitude error: where they agree, "
                     "the filter's error is the map's drift",
    FIGURES[2]: "Fig. 5 — KF relative-position error with ±3σ",
    FIGURES[3]: "Fig. 6 — KF relative-velocity error with ±3σ",
    FIGURES[4]: "Fig. 7 — mass-centre offset estimate with ±3σ and truth",
    FIGURES[5]: "Fig. 8 — EKF vs UKF attitude error with ±3σ",
    FIGURES[6]: "Fig. 9 — EKF vs UKF angular-velocity error with ±3σ",
    FIGURES[7]: "Fig. 10 — EKF inertia-ratio estimates (Σf,0 axes) with ±3σ and truth; "
                "their error over {inertia_panel}",
    FIGURES[8]: "Fig. 11 — UKF inertia-ratio estimates (Σf,0 axes) with ±3σ and truth; "
                "their error over {inertia_panel}",
    FIGURES[9]: "NEES of KF, EKF and UKF against the single-run 95 % χ² band",
    "detections.png": "Detections and labelled corners over one left image",
}


def _fmt(x, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, (list, tuple, np.ndarray)):
        return " / ".join(_fmt(v, digits) for v in x)
    if isinstance(x, dict):
        return " / ".join(_fmt(x[k], digits) for k in RATIO_NAMES if k in x)
    if isinstance(x, str):
        return x
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if not np.isfinite(x):
        return "—"
    return f"{x:.{digits}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"


def _get(m: Mapping | None, path: str):
    node = m
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def stated_setup_noise(scn: Scenario, range_m: float) -> dict:
    """First-order measurement noise the stated camera set-up gives at ``range_m`` [m].

    Stereo depth z = f B / d with d = u_l − u_r: σ_z = z² σ_d / (f B), σ_d = √2 σ_px;
    lateral σ = z σ_px / f.  The tilt of the TRIAD axis p1→p2 of length L by two
    independent depth errors is ≈ √2 σ_z / L [rad] (paper eq. 3 with α ≈ that tilt).
    """
    f = scn.camera.focal_px
    B = float(np.linalg.norm(np.subtract(scn.camera.right_position_chs_m,
                                         scn.camera.left_position_chs_m)))
    s = scn.camera.pixel_noise_px
    sig_z = range_m ** 2 * np.sqrt(2.0) * s / (f * B)
    sig_xy = range_m * s / f
    feats = scn.target.feature_positions()
    ids = list(scn.estimation.initial_frame_ids or sorted(feats)[:3])
    L = float(np.linalg.norm(feats[ids[1]] - feats[ids[0]]))
    tilt = np.sqrt(2.0) * sig_z / L
    # eq. (3): φ² = ½(α1² + α2²)(1 + csc²θ), θ the angle at p1 between p1p2 and p1p3
    a, c = feats[ids[1]] - feats[ids[0]], feats[ids[2]] - feats[ids[0]]
    theta = np.arccos(a @ c / np.linalg.norm(a) / np.linalg.norm(c))
    L3 = float(np.linalg.norm(c))
    a1, a2 = np.sqrt(2.0) * sig_z / L, np.sqrt(2.0) * sig_z / L3
    phi = np.sqrt(0.5 * (a1 ** 2 + a2 ** 2) * (1 + 1 / np.sin(theta) ** 2))
    return {"range_m": range_m, "focal_px": f, "baseline_m": B, "sigma_px": s,
            "sigma_depth_mm": 1e3 * sig_z, "sigma_lateral_mm": 1e3 * sig_xy,
            "triad_axis_tilt_deg": float(np.rad2deg(tilt)),
            "triad_eq3_phi_deg": float(np.rad2deg(phi)),
            "paper_R1_sigma_mm": 1e3 * np.sqrt(scn.estimation.kf.R_diag_m2)}


def predicted_triad_sigma_deg(run_dir: Path, scn: Scenario, rng: np.random.Generator,
                              n_frames: int = 100, n_draws: int = 10) -> list[float]:
    """(3,) per-axis σ [deg] of single-frame TRIAD on the stated set-up, by simulation.

    Independent of the back end: the scenario's initial frame points are projected into
    both cameras at ``n_frames`` truth samples, given N(0, σ_px²) pixel noise ``n_draws``
    times, triangulated (pipeline.rig) and put through eq. (2); the error rotation vector
    of R_feat_from_cam is resolved in feature (tgt) axes.  No feature loss, no chaining.
    """
    from pipeline.evaluate import _true_points_cam, triad_R_frame_from_x
    from pipeline.rig import StereoRig
    from scipy.spatial.transform import Rotation
    rig = StereoRig.from_config(scn.camera)
    feats = scn.target.feature_positions()
    ids = list(scn.estimation.initial_frame_ids or sorted(feats)[:3])
    P = np.array([feats[i] for i in ids])
    truth = read_csv(run_dir / "truth.csv")
    n = len(truth["t"])
    errs = []
    for k in np.linspace(0, n - 1, min(n_frames, n)).astype(int):
        row = {c: v[k] for c, v in truth.items()}
        p_cam = _true_points_cam(row, scn, P)
        R_fc_true = triad_R_frame_from_x(*p_cam)          # feat <- cam from noise-free points
        uvl, _ = rig.project(p_cam, "left")
        uvr, _ = rig.project(p_cam, "right")
        s_px = scn.camera.pixel_noise_px
        for _ in range(n_draws):
            q, _ = rig.triangulate(uvl + rng.normal(0, s_px, uvl.shape),
                                   uvr + rng.normal(0, s_px, uvr.shape), s_px)
            R_fc = triad_R_frame_from_x(*q)
            errs.append(Rotation.from_matrix(R_fc @ R_fc_true.T).as_rotvec())
    return np.rad2deg(np.std(errs, axis=0, ddof=1)).tolist()


def mean_feature_depth(run_dir: Path, scn: Scenario) -> float:
    """Mean depth z_cam [m] of the Table 2 features over the run (from truth.csv)."""
    from pipeline.evaluate import _true_points_cam
    truth = read_csv(run_dir / "truth.csv")
    P = np.array(list(scn.target.feature_positions().values()))
    step = max(1, len(truth["t"]) // 200)
    z = [_true_points_cam({c: v[k] for c, v in truth.items()}, scn, P)[:, 2]
         for k in range(0, len(truth["t"]), step)]
    return float(np.mean(z))


def _acceptance(m: Mapping, t_end: float | None = None) -> str:
    """The issues' must-show thresholds with this run's figures (pass/fail); t_end [s]: the
    run's last sample (a convergence that did not come by then)."""
    def worst(path):
        v = _get(m, path)
        if v is None:
            return None
        if isinstance(v, Mapping):
            v = list(v.values())
        return float(np.max(np.abs(v)))
    def over(path):                      # the window the figure is of, as the run covers it
        w = _get(m, path)
        return "(no sample in its window)" if w is None else f"over {w[0]:g}–{w[1]:g} s"
    checks = [(f"mass-centre error per axis, max {over('translation.window_s')} [mm]",
               worst("translation.com_err_mm"), 10.0)]
    for f in FILTERS:
        win = over(f"rotation.{f}.window_s")
        checks += [(f"{f.upper()} attitude error, max {win} [deg]",
                    worst(f"rotation.{f}.attitude_err_max_deg"), 0.5),
                   (f"{f.upper()} rate error, max {win} [deg/s]",
                    worst(f"rotation.{f}.omega_err_max_deg_s"), 0.1)]
    rendered = m.get("mode") == "rendered"
    checks.append((f"UKF inertia ratios vs truth, max "
                   f"{over('rotation.ukf.inertia_window_s')} [-]",
                   worst("rotation.ukf.inertia_ratio_err_max"), 0.03 if rendered else 0.02))
    if rendered:
        checks += [("corner pixel error RMS [px]", _get(m, "front_end.pixel_err_rms_px"), 0.3),
                   ("false-match rate [-]", _get(m, "front_end.false_match_rate"), 0.01),
                   ("longest gap with < 3 features [frames]",
                    _get(m, "front_end.longest_gap_fewer_than_3_frames"), 2)]
    rows = [_convergence_row(m, t_end)]
    for name, v, lim in checks:
        rows.append([name, f"≤ {_fmt(lim)}", _fmt(v),
                     "—" if v is None else ("pass" if v <= lim else "FAIL")])
    return _table(["requirement", "limit",
                   "this run", "result"], rows)


CONVERGED_BY_S = 20.0                    # the paper's "< 20 s" (section 6), the acceptance limit
PAPER_ROTATION_WINDOW_S = (50.0, 300.0)  # the window of the paper's attitude maxima (section 6)


def _convergence_row(m: Mapping, t_end: float | None) -> list[str]:
    """The acceptance row of the translation's convergence (``converged_s``: the time after
    which the errors stay within their limits to the run's end).  A run that ends before
    the limit can tell neither way for sure: not converged yet is no failure, and within the
    limits to its end is a pass only that far."""
    lim = CONVERGED_BY_S
    name = f"translation converged by {lim:g} s [s]"
    v = _get(m, "translation.converged_s")
    short = t_end is not None and t_end < lim
    if _not_converged_yet(m):
        return [name, f"≤ {lim:g}", _not_converged(t_end),
                "— (the run ends first)" if short else "FAIL"]
    verdict = "—" if v is None else ("FAIL" if v > lim else
                                     f"pass (held to {t_end:g} s only)" if short else "pass")
    return [name, f"≤ {lim:g}", _fmt(v), verdict]


def _not_converged_yet(m: Mapping) -> bool:
    """The run has translation figures but its errors are not within the limits at its end."""
    return _get(m, "translation") is not None and _get(m, "translation.converged_s") is None


def _not_converged(t_end: float | None) -> str:
    """The convergence cell of a run whose errors are not within the limits at its end."""
    return "never" if t_end is None else f"not by {t_end:g} s"


def _run_end(m: Mapping) -> float | None:
    """A run's last sample [s] as its metrics give it (the translation window's end)."""
    w = _get(m, "translation.window_s")
    return None if not w else float(w[1])


def _rotation_note(m: Mapping, who: str = "this run ") -> str:
    """" (this run over 50–56 s)" where the run's rotation window (as it covers it) is not
    the paper's 50–300 s, " (this run: no sample in its window)" where it has none; ``who``
    starts the note ("" for " (over 50–56 s)")."""
    w = _get(m, "rotation.ukf.window_s")
    if w is None:
        if not _get(m, "rotation"):
            return ""
        return f" ({who.strip()}: no sample in its window)" if who else " (no sample in its window)"
    if tuple(w) == PAPER_ROTATION_WINDOW_S:
        return ""
    return f" ({who}over {w[0]:g}–{w[1]:g} s)"


def _has_inertia_estimate(m: Mapping) -> bool:
    return any(_get(m, f"rotation.{f}.inertia_ratios_body") for f in FILTERS)


def _ratio(ours, paper) -> str:
    try:
        r = np.asarray(ours, float) / np.asarray(paper, float)
        return _fmt(r, 2)
    except (TypeError, ValueError):
        return "—"


def _paper_table(m: Mapping, others: Mapping[str, Mapping], t_end: float | None = None) -> str:
    """Every figure the paper reports, ours beside it (and other runs').

    The rows over the rotation window name this run's part of it where that is not the
    paper's (:func:`_rotation_note`); t_end [s]: the run's last sample, for a convergence
    that did not come by then."""
    rows = []
    spec = [
        ("TRIAD σ [deg]", "attitude_determination.triad.std_deg"),
        ("TRIAD robust σ [deg] (not in paper)", "attitude_determination.triad.robust_std_deg"),
        ("QUEST σ [deg]", "attitude_determination.quest.std_deg"),
        ("QUEST robust σ [deg] (not in paper)", "attitude_determination.quest.robust_std_deg"),
        ("rigid fit σ [deg] (not in paper)", "attitude_determination.rigid.std_deg"),
        ("TRIAD mean error [deg] (not in paper)", "attitude_determination.triad.mean_deg"),
        ("QUEST mean error [deg] (not in paper)", "attitude_determination.quest.mean_deg"),
        ("rigid fit mean error [deg] (not in paper)", "attitude_determination.rigid.mean_deg"),
        ("position error max [mm]", "translation.position_err_max_mm"),
        ("velocity error max [mm/s]", "translation.velocity_err_max_mm_s"),
        ("mass-centre error max [mm]", "translation.com_err_mm"),
        ("mass-centre error at the end [mm] (not in paper)", "translation.com_err_final_mm"),
        ("translation converged [s]", "translation.converged_s"),
        ("UKF attitude error max [deg]", "rotation.ukf.attitude_err_max_deg"),
        ("EKF attitude error max [deg]", "rotation.ekf.attitude_err_max_deg"),
        ("UKF rate error max [deg/s]", "rotation.ukf.omega_err_max_deg_s"),
        ("EKF rate error max [deg/s]", "rotation.ekf.omega_err_max_deg_s"),
    ]
    rot_note = _rotation_note(m)

    def cell(mm: Mapping, path: str, end: float | None) -> str:
        if path == "translation.converged_s" and _not_converged_yet(mm):
            return _not_converged(end)
        return _fmt(_get(mm, path))

    for name, path in spec:
        ours = _get(m, path)
        if path.startswith("rotation."):
            name = name.replace(" [", rot_note + " [")
        row = [name, _fmt(_get(PAPER, path)), cell(m, path, t_end)]
        row += [cell(o, path, _run_end(o)) for o in others.values()]
        row.append(_ratio(ours, _get(PAPER, path)) if "converged" not in path else "—")
        rows.append(row)
    header = ["quantity (x / y / z)", "paper", f"this run ({m.get('mode', '?')})"]
    header += [f"{k} ({o.get('mode', '?')})" for k, o in others.items()] + ["this / paper"]
    return _table(header, rows)


def _table3(m: Mapping, others: Mapping[str, Mapping]) -> str:
    P = PAPER["rotation"]["ukf"]
    rows = [["true (eq. 52, body)"] + [_fmt(P["inertia_ratios_true"][k]) for k in RATIO_NAMES],
            ["paper UKF 200-250 s"] + [_fmt(P["inertia_ratios"][k]) for k in RATIO_NAMES]]
    for label, mm in [("this run", m)] + list(others.items()):
        for f in FILTERS:
            b = _get(mm, f"rotation.{f}.inertia_ratios_body")
            if b:
                rows.append([f"{label} {f.upper()}"] + [f"{b[k]:.3f}" for k in RATIO_NAMES])
    return _table(["body axes"] + [f"{k}/Ixx" for k in RATIO_NAMES], rows)


def _table_tgt(m: Mapping) -> str:
    rows = []
    tr = _get(m, "rotation.ukf.inertia_ratios_true")
    if tr:
        rows.append(["truth in Σf,0 axes"] + [f"{tr[k]:.4f}" for k in RATIO_NAMES])
    for f in FILTERS:
        est = _get(m, f"rotation.{f}.inertia_ratios")
        err = _get(m, f"rotation.{f}.inertia_ratio_err_max")
        if est:
            rows.append([f"{f.upper()} mean"] + [f"{est[k]:.4f}" for k in RATIO_NAMES])
        if err:
            rows.append([f"{f.upper()} max abs error"] + [f"{err[k]:.4f}" for k in RATIO_NAMES])
    return _table(["Σf,0 (filter) axes"] + [f"{k}/Ixx" for k in RATIO_NAMES], rows)


def _nees_table(m: Mapping, n_frames: dict[str, int]) -> str:
    rows = []
    for name, path, key in [("KF (ρ, ρ̇, b)", "translation", "kf"),
                            ("EKF (δθ, δω, δI)", "rotation.ekf", "rot"),
                            ("UKF (δθ, δω, δI)", "rotation.ukf", "rot")]:
        blk = _get(m, path) or {}
        for q in ("nees", "nis"):
            mean, dof = blk.get(f"{q}_mean"), blk.get(f"{q}_dof")
            if dof is None:
                continue
            n = n_frames[key]
            if not n:                       # no sample in the filter's window: no band
                rows.append([name, q.upper(), str(dof), _fmt(mean), "—", "—"])
                continue
            lo, hi = chi2_band(dof, n)
            verdict = "—" if mean is None else ("inside" if lo <= mean <= hi else
                                                ("below (conservative)" if mean < lo
                                                 else "above (overconfident)"))
            rows.append([name, q.upper(), str(dof), _fmt(mean), f"{lo:.2f} – {hi:.2f}", verdict])
    return _table(["filter", "statistic", "dof", "time-average", "95 % band (white errors)",
                   "verdict"], rows)


def _explanations(m: Mapping, noise: dict, scn: Scenario, reframes: list | None = None,
                  noise_mode: str = "paper") -> str:
    """The paper-versus-us paragraphs; ``reframes`` feature_map.json's (the chained frames
    TRIAD moved to), ``noise_mode`` the back end's measurement-noise mode."""
    lines = []
    tri = _get(m, "attitude_determination.triad.std_deg")
    que = _get(m, "attitude_determination.quest.std_deg")
    rig = _get(m, "attitude_determination.rigid.std_deg")
    rendered = m.get("mode") == "rendered"
    steps = [(f"{float(r['t']):g}", ", ".join(str(int(i)) for i in r["ids"]))
             for r in reframes or [] if r.get("ids")]
    chained = ("; ".join(f"after {t} s on the chained frame of points {ids}"
                         for t, ids in steps) if len(steps) <= 3 else
               f"on {len(steps)} chained frames in turn, the first after {steps[0][0]} s "
               f"(points {steps[0][1]}), the last after {steps[-1][0]} s (points "
               f"{steps[-1][1]})")
    res_px = scn.render.resolution_px or scn.camera.resolution_px
    measured = (f"The back end measures TRIAD σ {_fmt(tri)}° and QUEST σ {_fmt(que)}°"
                + (f" (TRIAD {chained})" if chained else "") + "."
                if tri is not None or que is not None else
                f"This run's back end measures the attitude by the rigid fit of all mapped "
                f"points instead: σ {_fmt(rig)}°.")
    paper_tri = np.mean(PAPER["attitude_determination"]["triad"]["std_deg"])
    sim = noise.get("triad_sim_sigma_deg")
    factor = (np.mean(sim) if sim else np.mean(tri) if tri else noise["triad_eq3_phi_deg"]) / paper_tri
    lines.append(
        f"- **TRIAD/QUEST σ.** With the paper's stated camera (f = {noise['focal_px']:.1f} px, "
        f"B = {noise['baseline_m']:.2f} m, σ = {noise['sigma_px']:g} px"
        + (f" at {scn.camera.resolution_px[0]}×{scn.camera.resolution_px[1]}; this "
           f"run's images are {res_px[0]}×{res_px[1]} renders and it measures their corner noise"
           if rendered else "")
        + f") at the feature "
        f"range {noise['range_m']:.2f} m, one point's depth σ is "
        f"{noise['sigma_depth_mm']:.1f} mm (lateral {noise['sigma_lateral_mm']:.2f} mm). Two "
        f"such errors tilt the TRIAD axis p1→p2 by ≈ {noise['triad_axis_tilt_deg']:.2f}° and "
        f"eq. (3) gives φ ≈ {noise['triad_eq3_phi_deg']:.2f}° for a face seen square on. "
        f"Simulating single-frame TRIAD on points {list(scn.estimation.initial_frame_ids or [])} "
        f"over this run's geometry (project, add noise, triangulate, eq. 2; no back end) gives "
        f"σ = {_fmt(noise.get('triad_sim_sigma_deg'))}° per tgt axis — the set-up's own "
        f"figure, several times the 0.27°/0.11°/0.26° the paper reports. {measured} "
        f"We do not tune the truth to match; "
        f"the paper's values would need ≈ {factor:.1f}× less depth noise than its stated "
        f"camera gives (e.g. σ ≈ {noise['sigma_px'] / factor:.2f} px, or a "
        f"{noise['baseline_m'] * factor:.1f} m baseline). Rotation about the line of sight is "
        f"disturbed only by the lateral errors, ≈ "
        f"{noise['sigma_depth_mm'] / max(noise['sigma_lateral_mm'], 1e-12):.0f}× smaller than "
        f"the depth errors, so one axis is much better than the other two while that axis "
        f"stays near the line of sight; the tumble mixes the axes over the run.")
    if noise_mode == "paper":
        lines.append(
            f"- **R1 of the KF.** The paper's R1 = {scn.estimation.kf.R_diag_m2:g} m² is "
            f"σ = {noise['paper_R1_sigma_mm']:.0f} mm per axis: about one point's depth σ, "
            f"but applied to the average of all tracked points (eq. 17) and to all three "
            f"axes, so it overstates the lateral noise by "
            f"~{noise['sigma_depth_mm'] / max(noise['sigma_lateral_mm'], 1e-12):.0f}× and "
            f"ignores the attitude error that eq. (17) multiplies by |r_i| ≈ 1 m. The NEES "
            f"table says which way that tuning errs in this run.")
    else:
        lines.append(
            "- **R1 of the KF.** Not the paper's constant R1: this run propagates each "
            "frame's measurement noise from its points' triangulation covariances and the "
            "attitude's (measurement noise 'propagated'), so the NEES table tests that "
            "propagation rather than a tuning.")
    pos = _get(m, "translation.position_err_max_mm")
    res = _get(m, "translation.eq17_residual_at_truth_rms_mm")
    if pos:
        ratio = np.asarray(pos) / np.asarray(PAPER["translation"]["position_err_max_mm"])
        text = (f"- **Position/velocity/mass centre.** From {scn.evaluation.convergence_s:g} s "
                f"on, our position maxima are {_fmt(ratio, 2)}× the paper's bounds. ")
        if res and np.max(pos) > 5.0 * 3.0 * np.max(res):
            text += (f"That is far above what the measurements allow: eq. (17) evaluated with "
                     f"the true ρ, b and attitude leaves only {_fmt(res)} mm RMS (no filter "
                     f"involved), so the KF does not reach its measurements' accuracy — its "
                     f"ρ/b separation, its attitude input or its tuning is at fault, not the "
                     f"measurements or the evaluator (the NEES table below says whether its "
                     f"stated covariance is too small or too large).")
        else:
            text += (f"Eq. (17) carries the attitude error (TRIAD tilt × |r_i + b|), so the "
                     f"larger single-frame attitude noise of the stated set-up propagates into "
                     f"ρ and b"
                     + (f"; with the true attitude eq. (17) leaves {_fmt(res)} mm RMS" if res
                        else "")
                     + ". The y axis (along the optical axis, the depth direction) is the "
                       "worst, as the paper also finds.")
        al, ac = (_get(m, "translation.com_err_final_along_spin_mm"),
                  _get(m, "translation.com_err_final_across_spin_mm"))
        if al is not None and ac is not None:
            text += (f" At the end of the run the mass-centre error is {al:.1f} mm along the "
                     f"mean spin axis and {ac:.1f} mm across it")
            if al > 3.0 * ac and al > 1.0:          # the part along the spin axis dominates
                text += (f": eq. (17) sees C_t^o b, and the component along the spin axis "
                         f"rotates only with the nutation and the orbital rate, so within "
                         f"{scn.run.duration_s:g} s it is hard to tell from ρ.")
            else:
                text += "."
        lines.append(text)
    e, u = _get(m, "rotation.ekf.attitude_err_max_deg"), _get(m, "rotation.ukf.attitude_err_max_deg")
    if e and u:
        r = np.asarray(e) / np.asarray(u)
        lines.append(
            f"- **EKF vs UKF.** The paper finds the UKF 4-5× better in attitude "
            f"(0.38/0.52/0.34° vs 0.08/0.12/0.08°, over "
            f"{PAPER_ROTATION_WINDOW_S[0]:g}–{PAPER_ROTATION_WINDOW_S[1]:g} s). Here the EKF/UKF "
            f"max-error ratio{_rotation_note(m, who='')} is "
            f"{_fmt(r, 2)}. Both filters share one model, one multiplicative error state and "
            f"the same noise; at {scn.run.camera_rate_hz:g} Hz the target turns "
            f"{np.rad2deg(np.linalg.norm(np.deg2rad(scn.target.omega0_deg_s))) / scn.run.camera_rate_hz:.2f}° "
            f"per step and the filters' errors are of order a degree or less, so the model is "
            f"nearly linear over a step and a carefully linearised EKF should not be much worse "
            f"than the UKF. A large gap like the paper's more plausibly comes from how that EKF "
            f"was discretised (Φ = I + A T, eq. 38) or tuned than from the filter type; we did "
            f"not weaken either filter to reproduce it.")
    if _has_inertia_estimate(m):
        lines.append(
            "- **Table 3.** The filters estimate the ratios in Σf,0 axes (the only axes they "
            "can know); the evaluator rotates the window mean back into body axes with the "
            "true R_feat0_from_body for the paper's comparison. The paper prints two "
            "decimals, so differences below 0.005 are not resolvable against it.")
    lines.append(
        "- **Convergence.** `converged_s` is the earliest time after which every axis of the "
        "position, velocity and mass-centre errors stays below 10 mm, 1 mm/s and 10 mm to the "
        "end of the run (the paper does not define its '< 20 s')."
        + ("" if _get(m, "translation.inside_3sigma_frac") is None else
           f" Of the KF's error samples after {scn.evaluation.convergence_s:g} s, "
           f"{_pct(_get(m, 'translation.inside_3sigma_frac'))} lie inside its own ±3σ."))
    return "\n".join(lines) + "\n"


def _reframes(run_dir: Path) -> list:
    """feature_map.json's re-framings ([{t, ids}]); [] when the file or key is absent."""
    path = run_dir / "feature_map.json"
    return list((read_json(path).get("reframes") or [])) if path.exists() else []


def _labelled(compare_to) -> dict:
    """``compare_to`` as {label: path}: None -> {}, one path -> {its name: it}."""
    if compare_to is None:
        return {}
    if isinstance(compare_to, (str, Path)):
        return {Path(compare_to).name: compare_to}
    return dict(compare_to)


def _load_others(compare_to) -> dict[str, dict]:
    out = {}
    for label, p in _labelled(compare_to).items():
        p = Path(p)
        mp = p / "metrics.json" if p.is_dir() else p
        if mp.exists():
            out[str(label)] = read_json(mp)
        elif p.is_dir() and (p / "estimates.csv").is_file():
            # evaluated here, nothing written into the other run's directory
            run, s, assoc = run_series(p)
            out[str(label)] = json_safe(compute_metrics(run, s, assoc))
        else:
            raise RunFileError(f"{mp}: no metrics.json to compare with, and {p} holds no "
                               f"run to evaluate (run `satpose run --out {p}` first)")
    return out


def _others_differ(compare_to, scn: Scenario) -> str:
    """One sentence per run set beside this one: the scenario keys in which it differs
    (its scenario.toml against this run's; the [meta] block aside), so that a column of
    another duration, noise or window is not read as like for like."""
    from pipeline.run import differing_keys
    from scenes.config import ScenarioError
    lines = []
    for label, p in _labelled(compare_to).items():
        p = Path(p)
        path = (p if p.is_dir() else p.parent) / "scenario.toml"
        if not path.is_file():
            continue
        try:
            other = load_scenario(path)
        except ScenarioError as exc:         # an older version's file: the figures still do
            lines.append(f"`{label}`'s scenario.toml does not read here ({exc}), so how it "
                         f"differs from this run is not said.")
            continue
        diff = differing_keys(other, scn)
        if not diff:
            lines.append(f"`{label}` has the same scenario as this run (its [meta] block aside).")
            continue
        shown = "; ".join(f"{k} = {_fmt_value(there)} there, {_fmt_value(here)} here"
                          for k, there, here in diff[:6])
        more = f"; and {len(diff) - 6} more keys" if len(diff) > 6 else ""
        lines.append(f"`{label}` differs from this run's scenario in {shown}{more}.")
    return "\n".join(lines) + "\n" if lines else ""


def _fmt_value(v) -> str:
    return "—" if v is None else f"{v:g}" if isinstance(v, float) else str(v)


def _pct(x) -> str:
    return "—" if x is None else f"{100.0 * x:.1f} %"


def _us(x) -> str:
    return "—" if x is None else f"{1e6 * x:.3g} µs"


def _lighting_summary(light: Mapping, eclipse: Mapping | None,
                      saturated: Mapping | None = None,
                      exposure: Mapping | None = None) -> list[str]:
    """Sentences on what shadows, glints, saturated faces and the eclipse cost the front
    end (and the filters), from ``front_end.lighting``, ``front_end.saturated_fraction``,
    ``front_end.exposure_s`` and ``eclipse``; a line only where both sides of its
    comparison have corners."""
    def versus(a: Mapping, b: Mapping, b_is: str) -> str:
        out = (f"is matched {_pct(a['match_rate'])} of the time against "
               f"{_pct(b['match_rate'])} {b_is}")
        if a.get("pixel_err_rms_px") is None or b.get("pixel_err_rms_px") is None:
            return out + " (too few matched to compare their pixel error)"
        return (out + f", at {_fmt(a['pixel_err_rms_px'])} px RMS against "
                f"{_fmt(b['pixel_err_rms_px'])} px")

    out = []
    lit, shade = light.get("lit") or {}, light.get("self_shadow") or {}
    if lit.get("match_rate") is not None and shade.get("match_rate") is not None:
        out.append("Self-shadow: a visible corner the sun does not reach (in a sunlit frame) "
                   + versus(shade, lit, "for lit corners") + ".")
    near, away = light.get("near_glint") or {}, light.get("away_from_glint") or {}
    if near.get("match_rate") is not None and away.get("match_rate") is not None:
        out.append("Glints: a corner with a glint near it (within one to two coarse corner "
                   "windows) " + versus(near, away, "away from glints")
                   + f"; {near.get('n_points')} points near a glint were handed over "
                   f"(summed over the frames), "
                   f"{_pct(near.get('false_match_rate'))} of them false "
                   f"({_pct(away.get('false_match_rate'))} away).")
    near, away = light.get("near_saturated_face") or {}, light.get("away_from_saturated_face") or {}
    if near.get("match_rate") is not None and away.get("match_rate") is not None:
        out.append("Saturated faces: a corner with a face in saturation near it (a saturated "
                   "region larger than a glint, within one to two coarse corner windows) "
                   + versus(near, away, "away from them")
                   + f"; {near.get('n_points')} points near one were handed over (summed over "
                   f"the frames), {_pct(near.get('false_match_rate'))} of them false "
                   f"({_pct(away.get('false_match_rate'))} away).")
    if saturated and saturated.get("max"):
        out.append(f"Saturation: the sensor clipped {_pct(saturated.get('mean'))} of the "
                   f"pixels over all images, at most {_pct(saturated.get('max'))} of one "
                   f"(t = {_fmt(saturated.get('t_max_s'))} s).")
    if exposure and exposure.get("median") is not None:
        if _us(exposure["min"]) == _us(exposure["max"]):
            out.append(f"Exposure: auto-exposure, at {_us(exposure['max'])} in every frame."
                       if exposure.get("auto") else
                       f"Exposure: fixed at {_us(exposure['max'])}.")
        else:
            out.append(f"Exposure: {_us(exposure['min'])} to {_us(exposure['max'])} "
                       f"(median {_us(exposure['median'])}), shortest at "
                       f"t = {_fmt(exposure.get('t_min_s'))} s; the phase table gives each "
                       f"phase's median.")
    ecl = light.get("eclipse_frames") or {}
    if eclipse and ecl.get("match_rate") is not None:
        sun, dark = eclipse.get("sunlit") or {}, eclipse.get("eclipse") or {}
        light_src = "lit by Earthshine only" if eclipse.get("earthshine", True) else "unlit"
        out.append(f"Eclipse: in the Earth's shadow ({eclipse.get('n_frames')} frames, "
                   f"{light_src}) corners are matched {_pct(ecl['match_rate'])} of the "
                   f"time at {_fmt(ecl.get('pixel_err_rms_px'))} px RMS; the estimators get "
                   f"{_fmt(dark.get('features_per_frame'))} points per frame against "
                   f"{_fmt(sun.get('features_per_frame'))} in sunlight, and the UKF attitude "
                   f"error over the rotation window's eclipse frames is "
                   f"{_fmt(_get(dark, 'ukf.attitude_err_rms_deg'))}° RMS against "
                   f"{_fmt(_get(sun, 'ukf.attitude_err_rms_deg'))}° over its sunlit ones "
                   f"(section Eclipse; the by-phase table shows where points run out).")
    return out


def _front_end_section(m: Mapping, others: Mapping[str, Mapping]) -> str:
    fe = m.get("front_end")
    if not fe:
        return ""
    keys = [("corner pixel error RMS [px]", "pixel_err_rms_px", "≤ 0.3"),
            ("… its part constant along each track: a point off its vertex, as the map "
             "takes it [px]", "pixel_err_track_offset_rms_px", "—"),
            ("… its part varying from frame to frame: noise and slide (the two add in "
             "squares) [px]", "pixel_err_about_track_rms_px", "—"),
            ("stereo match rate", "match_rate", "—"),
            ("false-match rate (of points to estimators; not its track's body point, "
             "or track off the surface)", "false_match_rate", "≤ 0.01"),
            ("points on no labelled corner (information)", "unlabelled_point_rate", "—"),
            ("points off their track's point across the view (covariance-free; information)",
             "sliding_point_rate", "—"),
            ("offset across the view from the track's point RMS [px]",
             "across_view_offset_rms_px", "—"),
            ("triangulation error RMS, labelled corners [mm]", "triangulation_err_rms_mm", "—"),
            ("distance to the true surface RMS, all points [mm]", "surface_distance_rms_mm",
             "—"),
            ("triangulation NEES mean (3 if consistent)", "triangulation_nees_mean", "3"),
            ("frames with < 3 features", "frames_with_fewer_than_3_features", "—"),
            ("longest gap with < 3 features [frames]", "longest_gap_fewer_than_3_frames", "≤ 2"),
            ("tracks / mean / max length [frames]", None, "—")]
    rows = []
    for name, k, req in keys:
        if k is None:
            tl = fe.get("track_lengths", {})
            v = f"{tl.get('n_tracks', '—')} / {_fmt(tl.get('mean'))} / {tl.get('max', '—')}"
        else:
            v = _fmt(fe.get(k))
        rows.append([name, req, v] + [_fmt(_get(o, f"front_end.{k}")) if k else "—"
                                      for o in others.values()])
    light = fe.get("lighting") or {}
    lrows = [[name.replace("_", " "), str(b.get("n_correct_points")), _fmt(b.get("pixel_err_rms_px")),
              _fmt(b.get("match_rate")), str(b.get("n_points", "—")),
              _fmt(b.get("false_match_rate"))] for name, b in light.items()]
    ltab = ("\nLighting: the same figures for corners lit by the sun, corners in shadow "
            "(self-shadow or eclipse; lit only by Earthshine), of those the self-shadowed ones "
            "in sunlit frames, frames in eclipse, and points "
            "with a glint (a small region saturated in the raw image) within one to two "
            "coarse corner windows (the 3 px cell, scaled with the width, and its neighbours) "
            "in either image "
            "or away from any, and the same for a face in saturation (a larger saturated "
            "region). Lit and shadowed are told apart only for labelled corners, so "
            "their points and false-match rate are left out.\n\n"
            + _table(["corners", "correct points", "pixel error RMS [px]", "match rate",
                      "points", "false-match rate"], lrows)
            if lrows else "")
    hurt = _lighting_summary(light, m.get("eclipse"), fe.get("saturated_fraction"),
                             fe.get("exposure_s"))
    ltab += ("\nWhich lighting hurts, and how much:\n\n" + "\n".join(f"- {h}" for h in hurt)
             + "\n") if hurt else ""
    kinds = fe.get("by_kind") or {}
    krows = [[name.replace("_", " "), str(b["n_correct_points"]), _fmt(b["pixel_err_rms_px"]),
              _fmt(b["pixel_err_median_px"]), _fmt(b["mean_square_share"])]
             for name, b in kinds.items()]
    ktab = ("\nBy kind of model corner: where the corner pixel error sits (a large RMS over "
            "a small median is a few rows on a neighbouring junction).\n\n"
            + _table(["corners", "correct points", "pixel error RMS [px]", "median [px]",
                      "share of the mean square"], krows) if krows else "")
    win = fe.get("windows") or []
    wrows = [[f"{_fmt(w['t0_s'])}–{_fmt(w['t1_s'])}", _fmt(w["points_per_frame"]),
              _fmt(w["labelled_per_frame"]), _fmt(w["false_match_rate"]),
              _fmt(w.get("sliding_point_rate")),
              _fmt(w["pixel_err_rms_px"]), _fmt(w.get("pixel_err_track_offset_rms_px")),
              _fmt(w.get("pixel_err_about_track_rms_px")),
              _fmt(w.get("pixel_err_split_row_share")),
              str(w["frames_with_fewer_than_3_features"]), _pct(w.get("saturated_fraction")),
              _us(w.get("exposure_s"))]
             for w in win]
    wtab = ("\nBy phase of the run: where the front end loses points, matches or accuracy.  "
            "The pixel error's split is taken within each window, over the tracks with at "
            f"least {SPLIT_MIN_ROWS} labelled rows there (that share of the labelled rows: "
            "where it is below 1 the two parts do not add up to the RMS); the share of the "
            "images' pixels the sensor clipped, and the images' median exposure.\n\n"
            + _table(["window [s]", "points / frame", "labelled / frame", "false-match rate",
                      "off their track", "pixel error RMS [px]", "constant along the track",
                      "varying", "rows in the split", "frames with < 3", "clipped pixels",
                      "exposure"],
                     wrows)
            if wrows else "")
    bk = (fe.get("bookkeeping") or {}).get("counters") or {}
    btext = ("\nFront-end bookkeeping (front_end.json): " + ", ".join(
        f"{k.replace('_', ' ')} {v}" for k, v in bk.items())
        + f"; ids the back end took for a lost mapped point: "
        f"{_get(m, 'frame.n_reidentified_ids')}; loop closures of the map: "
        f"{_get(m, 'frame.n_loop_closures')} ({_get(m, 'frame.n_map_adjustments')} of them "
        f"adjusting the whole map).\n" if bk else "")
    src, differs = fe.get("measurements_from"), fe.get("measurements_front_end_differs")
    reused = (f"The front end did not run in this run: its measurements, bookkeeping and "
              f"labels are those of `{src}` (`satpose run --measurements`), on the same "
              f"images" + (f"; but {differs}.\n\n" if differs else
                           ", by this front end (settings, code and libraries).\n\n")
              if src else "")
    return ("## Front end (rendered mode, truth used for evaluation only)\n\n" + reused +
            f"Pixel error, match rate and triangulation error: detections associated with "
            f"labelled model corners within {fe.get('association_tol_px')} px.  False "
            f"matches need no labels: a point handed to the estimators is false when, in "
            f"the body frame (true pose), it is not the same physical point as the rest of "
            f"its track (χ²(3) 99.9 % gate on its covariance) or its track's mean point lies "
            f"more than {_fmt(fe.get('surface_tol_mm'))} mm and 3σ off the target's surface "
            f"({fe.get('n_not_rigid', '—')} and {fe.get('n_off_surface', '—')} points of "
            f"{fe.get('n_points', '—')}).  That test trusts the stated covariance; the "
            f"points off their track's point are those more than "
            f"{_fmt(fe.get('slide_tol_px'))} px (in this run's images) across the view "
            f"from the median body point "
            f"of their track (true pose, no covariance), a check on it: a point off its "
            f"track that is not called false had a stated covariance too wide to tell.\n\n"
            + _table(["metric", "required", "this run"] + list(others), rows)
            + ltab + ktab + wtab + btext + "\n")


def _eclipse_section(m: Mapping) -> str:
    """The estimators sunlit and in the Earth's shadow (metrics ``eclipse``); "" without."""
    e = m.get("eclipse")
    if not e:
        return ""
    rows = []
    for phase in ("sunlit", "eclipse"):
        b = e.get(phase) or {}
        rows.append([phase, str(b.get("n_frames_rotation_window", "—")),
                     _fmt(b.get("features_per_frame")),
                     _fmt(_get(b, "ukf.attitude_err_rms_deg")),
                     _fmt(_get(b, "ukf.attitude_err_max_deg")),
                     _fmt(_get(b, "ukf.omega_err_rms_deg_s")),
                     _fmt(_get(b, "ekf.attitude_err_rms_deg")),
                     _fmt(_get(b, "kf.position_err_rms_mm")),
                     _fmt(_get(b, "kf.com_err_rms_mm"))])
    spans = ", ".join(f"{_fmt(a)}–{_fmt(b)} s" for a, b in e["intervals_s"])
    lit_by = ("only Earthshine lights it" if e.get("earthshine", True)
              else "nothing lights it (Earthshine is off)")
    return ("## Eclipse\n\n"
            f"The target is in the Earth's shadow at {spans} ({e['n_frames']} frames): "
            f"the sun is off and {lit_by}. The estimators' errors over the "
            "rotation window's frames (the KF's after the convergence time), in sunlight and "
            "in the shadow (RMS of the error's norm; max per axis):\n\n"
            + _table(["frames", "in rotation window", "features / frame",
                      "UKF attitude RMS [°]", "UKF attitude max [°]", "UKF rate RMS [°/s]",
                      "EKF attitude RMS [°]", "KF position RMS [mm]",
                      "mass-centre RMS [mm]"], rows) + "\n")


TIMING_LABELS = {
    "wall_s": "the run, without the report [s]",
    "render_s": "rendering [s]",
    "front_end_s": "front end [s]",
    "estimation_s": "back end: KF, EKF, UKF [s]",
    "measure_s": "synthetic measurements [s]",
    "report_s": "metrics, figures and report [s]",
    "front_end_s_per_pair": "front end per stereo pair [s]",
    "frames_rendered": "stereo pairs rendered by this run",
    "first_pair_s": "first pair's render, kernels compiled [s]",
    "s_per_stereo_pair": "render per later pair [s]",
    "jit_misses_after_first_frame": "kernels compiled after the first pair",
    "render_resolution_px": "render resolution [px]",
    "spp": "samples per pixel",
    "sampler": "pixel sampler",
}


RENDER_ONLY_TIMING = ("render_s", "first_pair_s", "s_per_stereo_pair",
                      "jit_misses_after_first_frame")   # meaningless where nothing rendered


def _inertia_window_empty(m: Mapping) -> bool:
    """The run has no sample in the inertia (Table 3) window."""
    return _get(m, "rotation.ukf.inertia_window_s") is None


def _no_inertia_estimate(m: Mapping, ev, t_end: float | None) -> str:
    """The line under Table 3 where no filter has an inertia estimate over its window: the
    run has no sample in it, or the filters did not run through it (never started, stopped,
    or no truth frame to compare in)."""
    if _has_inertia_estimate(m):
        return ""
    a, b = ev.inertia_window_s
    if _inertia_window_empty(m):
        return ("\nNo EKF or UKF estimate: the run has no sample in the inertia window "
                f"({a:g}–{b:g} s)" + ("" if t_end is None else f"; it ends at {t_end:g} s")
                + ".\n")
    return (f"\nNo EKF or UKF estimate over the inertia window ({a:g}–{b:g} s): the filters "
            "did not run through it (see the top of the report and the warnings).\n")


def _front_end_settings(scn, mode: str | None) -> str:
    """The front-end settings a rendered run's scenario sets (its [frontend] table, as TOML
    writes them), for the report's first lines; "" when it sets none."""
    if mode != "rendered" or not scn.frontend:
        return ""
    given = ", ".join(f"{k} = {str(v).lower() if isinstance(v, bool) else repr(v)}"
                      for k, v in sorted(scn.frontend.items()))
    return f"Front end: {given} (the rest its defaults). "


def _covered(m: Mapping, path: str, window, t: np.ndarray) -> str:
    """" (no sample in it)" / " (here 50–60 s)" when the run (its samples ``t``) covers an
    evaluation window (metrics ``window_s``) not at all or only in part
    (:func:`~pipeline.evaluate.window_cut_short`); "" when whole."""
    got = _get(m, path)
    if got is None:
        return " (no sample in it)"
    if window_cut_short(*window, t):
        return f" (here {got[0]:g}–{got[1]:g} s)"
    return ""


def _map_turn_sentence(m: Mapping) -> str:
    """The map frame's turn against Σf,0 beside the UKF's error (frame.map_frame_turn), or
    "" without it."""
    mt = _get(m, "frame.map_frame_turn")
    if not mt or any(mt.get(k) is None for k in ("window_s", "smooth_s", "n_frames",
                                                  "max_deg", "rms_deg", "frame_rms_deg",
                                                  "ukf_rms_deg", "ukf_beyond_turn_rms_deg")):
        return ""
    v = lambda key: " / ".join(f"{x:.2f}" for x in mt[key])
    a, b = mt["window_s"]
    return (f" Over {a:g}–{b:g} s the map frame each rigid fit measured in turned against "
            f"Σf,0 (its {mt['smooth_s']:g} s running median, {mt['n_frames']} frames) by up "
            f"to {v('max_deg')}°, RMS {v('rms_deg')}° (x / y / z; frame by frame RMS "
            f"{v('frame_rms_deg')}°). The UKF's attitude error there is RMS "
            f"{v('ukf_rms_deg')}°, and {v('ukf_beyond_turn_rms_deg')}° once that turn is taken "
            f"out of it: as far as the second is below the first, the filter's error is the "
            f"map's drift, which the fits cannot show the filters (only a loop closure pulls "
            f"it back).")


def write_report(run_dir: str | Path, compare_to=None, metrics: dict | None = None,
                 consistency: str | Path | None = None) -> Path:
    """Write ``run_dir/report.md`` from its metrics.json (and figures); returns its path.

    compare_to: a run directory / metrics.json, or {label: path}, shown side by side.
    consistency: a Monte Carlo ``consistency.json`` to include.
    """
    run_dir = Path(run_dir)
    m = metrics if metrics is not None else read_json(run_dir / "metrics.json")
    others = _load_others(compare_to)
    scn = load_scenario(run_dir / "scenario.toml")
    noise = stated_setup_noise(scn, mean_feature_depth(run_dir, scn))
    noise["triad_sim_sigma_deg"] = predicted_triad_sigma_deg(run_dir, scn,
                                                             np.random.default_rng(scn.run.seed))
    est_t = read_csv(run_dir / "estimates.csv")["t"]
    fin_t = est_t[np.isfinite(est_t)]
    t_end = float(fin_t[-1]) if len(fin_t) else None
    ev = scn.evaluation
    n_frames = {"kf": int(window_mask(ev.convergence_s, np.inf, est_t).sum()),
                "rot": int(window_mask(*ev.rotation_window_s, est_t).sum())}
    method, noise_mode = attitude_and_noise(scn, m.get("mode", "synthetic"))
    parts = [f"# satpose report — `{run_dir.name}`\n",
             f"Mode **{m.get('mode')}**, seed {scn.run.seed}, {scn.run.duration_s:g} s at "
             f"{scn.run.camera_rate_hz:g} Hz; attitude measurement "
             f"{method.upper()}, measurement noise "
             f"'{noise_mode}'. Windows: translation from "
             f"{ev.convergence_s:g} s"
             f"{_covered(m, 'translation.window_s', (ev.convergence_s, np.inf), est_t)}, "
             f"rotation "
             f"{ev.rotation_window_s[0]:g}–{ev.rotation_window_s[1]:g} s"
             f"{_covered(m, 'rotation.ukf.window_s', ev.rotation_window_s, est_t)}, inertia "
             f"{ev.inertia_window_s[0]:g}–{ev.inertia_window_s[1]:g} s"
             f"{_covered(m, 'rotation.ukf.inertia_window_s', ev.inertia_window_s, est_t)}. "
             f"{_front_end_settings(scn, m.get('mode'))}"
             f"Paper: Yu et al. 2014, section 6.\n",
             *[f"**The {name.upper()} stopped at t = {f['t']:g} s** ({f['error']}); its "
               f"rows after that are empty and its figures cover the time before.\n"
               for name, f in sorted((m.get("filter_failures") or {}).items())],
             "## The paper's figures beside ours\n",
             "Maxima are of |error| per axis over the window; σ are sample standard "
             "deviations about the mean error (given below them) over all frames with a "
             "measurement.\n",
             _paper_table(m, others, t_end), _others_differ(compare_to, scn),
             "\n### Acceptance\n",
             "The project's limits for the paper's scenario (the rendered mode's on "
             "full-resolution images over the whole 300 s); each figure is over the window "
             "the run covers, named in its row.\n", _acceptance(m, t_end),
             "\n### Table 3 — inertia ratios (EKF and UKF, mean over the inertia window)\n",
             _table3(m, others), "\n", _table_tgt(m), _no_inertia_estimate(m, ev, t_end),
             "\n## Why the numbers differ from the paper\n",
             _explanations(m, noise, scn, _reframes(run_dir), noise_mode),
             "\n## Consistency (this run)\n",
             "Time-averaged NEES/NIS over the windows against the 95 % χ² band of the average "
             "of that many independent samples (errors are correlated in time, so a single "
             "run's band is only indicative; a Monte Carlo over seeds, `satpose montecarlo`, "
             "is the test).\n\n",
             _nees_table(m, n_frames), "\n"]
    cons = Path(consistency) if consistency else run_dir / "consistency.json"
    if cons.exists():
        parts.append(consistency_section(read_json(cons)))
    parts.append(_front_end_section(m, others))
    parts.append(_eclipse_section(m))
    fm = m.get("feature_map")
    if fm:
        turn = _get(m, "frame.map_rotation_err_deg")
        parts.append(f"Feature map: {fm['n_points']} points, largest error of a mapped "
                     f"point in Σf,0 {fm['point_err_max_mm']:.2f} mm"
                     + ("." if turn is None else
                        f"; the map as a whole stands {turn:.2f}° off Σf,0 as its first frame "
                        f"defined it (the frame every attitude error here is measured in).")
                     + _map_turn_sentence(m) + "\n\n")
    tm = dict(m.get("timing") or {})
    reused = tm.get("frames_rendered") == 0
    if reused:              # every image was on disk: no render time to give
        for k in RENDER_ONLY_TIMING:
            tm.pop(k, None)
    if any(v is not None for v in tm.values()):
        parts.append("## Timing\n\n" + _table(
            ["stage", "value", "key (timing.json)"],
            [[TIMING_LABELS.get(k, k.replace("_", " ")), _fmt(v), f"`{k}`"]
             for k, v in tm.items() if v is not None]) + "\n"
            + ("\nNo pair was rendered by this run: its images were on disk (rendered "
               "before, or another directory's, `run --images`).\n" if reused else ""))
    if m.get("warnings"):
        parts.append("## Warnings\n\n" + "\n".join(f"- {w}" for w in m["warnings"]) + "\n\n")
    parts.append("## Figures\n\n")
    a, b = ev.inertia_window_s
    inertia_panel = (f"the whole run (no sample in the {a:g}–{b:g} s Table 3 window)"
                     if _inertia_window_empty(m) else "the Table 3 window")
    for name, cap in CAPTIONS.items():
        cap = cap.format(inertia_panel=inertia_panel)
        if (run_dir / "figures" / name).exists():
            parts.append(f"![{cap}](figures/{name})\n\n*{cap}*\n\n")
    path = run_dir / "report.md"
    write_text(path, "\n".join(parts))
    return path


def consistency_section(c: Mapping) -> str:
    """Markdown table of a Monte Carlo consistency.json."""
    rows, empty = [], []
    for name, blk in c.get("filters", {}).items():
        win = blk.get("window_s")
        win_txt = "—" if not win else f"{win[0]:g}–{win[1]:g}"
        for q in ("nees", "nis"):
            b = blk.get(q)
            if not b:
                continue
            avg, (lo, hi) = b["average"], b["band"]
            if avg is None and q == "nees":
                empty.append(name.upper())
            cov = "P" if q == "nees" else "S = HPHᵀ + R"
            verdict = ("—" if avg is None else "consistent" if lo <= avg <= hi else
                       f"overconfident ({cov} too small)" if avg > hi
                       else f"conservative ({cov} too large)")
            rows.append([name.upper(), q.upper(), str(b["dof"]), win_txt, _fmt(avg),
                         f"{lo:.2f} – {hi:.2f}", _fmt(b["frac_steps_inside_band"]), verdict])
    block_rows = []
    for name, blk in c.get("filters", {}).items():
        for b, st in (blk.get("blocks") or {}).items():
            avg, (lo, hi) = st["average"], st["band"]
            verdict = ("—" if avg is None else "consistent" if lo <= avg <= hi else
                       "overconfident" if avg > hi else "conservative")
            block_rows.append([name.upper(), b.replace("_", " "), str(st["dof"]), _fmt(avg),
                               f"{lo:.2f} – {hi:.2f}", verdict])
    per_run = c.get("per_run") or []
    run_names = [f for f, blk in c.get("filters", {}).items()
                 if blk.get("nees") and any(r.get(f) is not None for r in per_run)]
    run_rows = ([[str(r["seed"])] + [_fmt(r.get(f)) for f in run_names] for r in per_run]
                if run_names else [])
    if run_rows:
        med = [np.median([r[f] for r in per_run if r.get(f) is not None]) for f in run_names]
        run_rows.append(["median"] + [_fmt(v) for v in med])
    dofs = {f: c["filters"][f]["nees"]["dof"] for f in run_names}
    extra = ""
    if block_rows:
        extra += ("\nBy block (each block's error against its own diagonal block of P; "
                  "consistent blocks with an inconsistent whole point at the "
                  "cross-covariances):\n\n"
                  + _table(["filter", "block", "dof", "average NEES", "95 % band (N runs)",
                            "verdict"], block_rows) + "\n")
    if run_rows:
        extra += ("\nEach run's mean NEES over the window (a few runs far above the rest "
                  "point at hard starts, all runs a little high at a missing noise term):\n\n"
                  + _table(["seed"] + [f"{f.upper()} ({dofs[f]} dof)" for f in run_names],
                           run_rows) + "\n")
    init = c.get("initial_estimate", "paper")
    init_txt = ("initial estimation errors drawn per run from each filter's P0"
                if init == "drawn" else "the paper's fixed initial errors in every run")
    return (f"## Monte Carlo consistency ({c.get('n_runs')} run{'s' * (c.get('n_runs') != 1)}, "
            f"measurement noise "
            f"'{c.get('measurement_noise')}', initial estimates '{init}')\n\n"
            f"Initial estimates: {init_txt}.\n\n"
            f"ANEES/ANIS: at each time step the mean over N = {c.get('n_runs')} runs, "
            f"compared with chi2.ppf([0.025, 0.975], N·dof)/N; 'average' is its mean over "
            f"the filter's window (KF from evaluation.convergence_s, EKF and UKF over "
            f"evaluation.rotation_window_s, as the runs cover them), judged against the "
            f"band in 'verdict'; 'fraction of steps inside' is the share of the window's "
            f"time steps whose ANEES or ANIS lies in the band.\n\n"
            + (f"{' and '.join(empty)}: no estimate inside {'its' if len(empty) == 1 else 'their'} "
               f"window (do the runs end before it starts?), so no average.\n\n"
               if empty else "")
            + (f"**{len(c['failed_runs'])} of {c.get('n_requested')} runs failed** and are "
               f"left out: " + "; ".join(f"seed {f['seed']}: {f['error']}"
                                         for f in c["failed_runs"]) + "\n\n"
               if c.get("failed_runs") else "")
            + _table(["filter", "statistic", "dof", "window [s]", "average",
                      "95 % band (N runs)", "fraction of steps inside", "verdict"], rows)
            + "\n" + extra)


def build_report(run_dir: str | Path, compare_to=None,
                 consistency: str | Path | None = None) -> Path:
    """Evaluate ``run_dir``, write metrics.json, figures/*.png and report.md; returns it.

    compare_to: another run directory (or {label: dir}) shown side by side, e.g. the
    synthetic sibling of a rendered run; consistency: a Monte Carlo consistency.json.
    """
    run_dir = Path(run_dir)
    run, s, assoc = run_series(run_dir)
    m = json_safe(compute_metrics(run, s, assoc))
    write_json(run_dir / "metrics.json", m)
    make_figures(run_dir, run, s, assoc)
    return write_report(run_dir, compare_to, metrics=m, consistency=consistency)
