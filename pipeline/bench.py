"""``satpose bench``: the performance table, every figure measured side by side in one run.

Stages: the synthetic 300 s paper run (truth, measurer, back end), one rendered stereo pair
(first pair with kernel compilation against later pairs, and the kernels compiled after the
first), the front end on those images, and the same pairs with the other pixel sampler
(``render.sampler``: independent against multijitter, notes §21); the rendered mode's back
end at a map adjustment, on synthetic problems of a long run's size: the bundle adjustment
of the map with diagonal pivots against SuperLU's partial pivoting (notes §28), and the KF
re-filter of every record's rigid fit and update in one batch against record by record
(notes §27–28).  Ratios are taken inside this one run, so a noisy shared machine shifts
numerator and denominator alike.
"""

from __future__ import annotations

import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from scenes.config import Scenario, ScenarioError


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_synthetic(scn: Scenario) -> dict:
    """Wall time of the whole synthetic run (no report), split by stage."""
    from pipeline.run import run_scenario
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        timing = run_scenario(scn, "synthetic", Path(tmp), progress=False, report=False)
        wall = time.perf_counter() - t0
    n = scn.run.n_steps
    return {"frames": n, "wall_s": wall, "estimation_s": timing["estimation_s"],
            "measure_s": timing["measure_s"], "frames_per_s": n / wall}


def bench_render(scn: Scenario, resolution: int, spp: int, pairs: int = 3,
                 sampler: str | None = None) -> dict:
    """Time ``pairs`` consecutive stereo pairs and run the front end on them (``sampler``:
    that ``render.sampler`` instead of the scenario's)."""
    from pipeline import sensor as snr
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.config import front_end_config
    from pipeline.render import TargetRenderer, jit_misses
    from pipeline.render_run import camera_json
    from pipeline.truth import simulate_truth

    over = {"render.resolution_px": (resolution, resolution), "render.spp": spp,
            "run.duration_s": pairs / scn.run.camera_rate_hz}
    if sampler is not None:
        over["render.sampler"] = sampler
    scn = scn.with_overrides(**over)
    truth = simulate_truth(scn)
    t0 = time.perf_counter()
    renderer = TargetRenderer(scn)
    load_s = time.perf_counter() - t0
    dr = renderer.dr
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    jit_misses(dr)
    front = FrontEnd(camera_json(renderer, scn), front_end_config(scn.frontend),
                     rng=np.random.default_rng(0))
    s_cfg, c_cfg = scn.render.sensor, scn.camera
    rng = np.random.default_rng(0)
    render_s, front_s, misses = [], [], []
    for k in range(pairs):
        renderer.set_frame(truth.R_cam_from_body[k], truth.p_com_cam[k],
                           renderer.light_for(truth.sun_cam[k], truth.earth_cam[k],
                                              bool(truth.eclipse[k])))
        t0 = time.perf_counter()
        rad = renderer.render(seed=k)
        render_s.append(time.perf_counter() - t0)
        misses.append(jit_misses(dr))
        dn = [snr.digitise(r, s_cfg, c_cfg.focal_length_mm, c_cfg.pixel_size_um,
                           s_cfg.exposure_s, rng) for r in rad]
        t0 = time.perf_counter()
        front.process(float(truth.t[k]), dn[0], dn[1])
        front_s.append(time.perf_counter() - t0)
    steady = float(np.mean(render_s[1:])) if pairs > 1 else render_s[0]
    return {"resolution_px": resolution, "spp": spp, "sampler": scn.render.sampler,
            "scene_load_s": load_s,
            "first_pair_s": render_s[0], "pair_s": steady,
            "first_over_steady": render_s[0] / steady,
            "kernels_compiled_after_first_pair": int(sum(misses[1:])),
            "front_end_pair_s": float(np.mean(front_s))}


def _map_problem(n_keyframes: int, n_points: int, rng: np.random.Generator,
                 window: float = 0.08, turns: float = 2.5):
    """A bundle adjustment of the size and shape the 150 s rendered set reaches (notes
    §28: 464 keyframes, 580 points, 16 points per keyframe, tracks of contiguous
    keyframes that come back a revolution later): ``n_points`` corners on the faces of a
    2 m cube turning ``turns`` times about a tilted axis 10 m in front of the camera over
    ``n_keyframes`` keyframes.  A corner is seen while its face is towards the camera and
    the turn is within its own ``window`` (a fraction of a revolution, at a random phase),
    with a stereo-like covariance (3 mm across, 15 mm along the line of sight), by
    keyframes mapped with poses that a random walk (0.05° and 1 mm per keyframe) has
    drifted.  The map frame's origin is a corner of the cube, as Σf,0's is a feature
    (eq. 4), which couples the poses' rotations and origins as in the tracker's problems,
    so that partial pivoting interchanges rows — less than on the tracker's own matrices:
    here it fills 1.2–1.6× as much as the diagonal pivots and factorises in about the same
    time, on the 150 s set's matrix at 150 s it filled 5× and took 9× as long (notes §28).
    Returns the keyframes."""
    from scipy.spatial.transform import Rotation

    from estimators.map_adjust import Keyframe
    face = rng.integers(0, 6, n_points)
    X = rng.uniform(-1.0, 1.0, (n_points, 3))
    normal = np.zeros((n_points, 3))
    sign = np.where(face % 2, 1.0, -1.0)
    X[np.arange(n_points), face // 2] = sign
    normal[np.arange(n_points), face // 2] = sign
    phase = rng.uniform(0.0, 1.0, n_points)
    axis = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    o = np.array([0.05, -0.02, 10.0])
    c0 = np.array([-1.0, -1.0, 1.0])                                  # Σf,0's origin
    cov = np.diag([0.003, 0.003, 0.015]) ** 2
    L = np.linalg.cholesky(cov)
    drift = Rotation.identity()
    shift = np.zeros(3)
    keyframes = []
    for k in range(n_keyframes):
        turn = turns * k / n_keyframes
        R = Rotation.from_rotvec(2 * np.pi * turn * axis).as_matrix()
        ids = np.flatnonzero((normal @ (R.T @ np.array([0.0, 0.0, -1.0])) > 0.2)
                             & ((turn - phase) % 1.0 < window))
        p = X[ids] @ R.T + o + rng.normal(size=(len(ids), 3)) @ L.T
        if k:
            drift = Rotation.from_rotvec(np.deg2rad(0.05) * rng.normal(size=3)) * drift
            shift = shift + rng.normal(0.0, 0.001, 3)
        keyframes.append(Keyframe(0.3 * k, ids, p, np.repeat(cov[None], len(ids), 0),
                                  drift.as_matrix() @ R, o + R @ c0 + shift))
    return keyframes


def bench_map_adjust(n_keyframes: int = 464, n_points: int = 580, seed: int = 0) -> dict:
    """``bundle_adjust`` of :func:`_map_problem` (one adjustment at a loop closure late in
    a long run) with diagonal pivots and with partial pivoting, side by side: wall time,
    the factorisation's fill, and how far apart the two solutions are (they solve the same
    normal equations)."""
    from estimators.feature_frame import ADJUST_FLOOR_M, ADJUST_ITERATIONS, RIGID_GATE
    from estimators.map_adjust import bundle_adjust
    keyframes = _map_problem(n_keyframes, n_points, np.random.default_rng(seed))
    out = {"keyframes": n_keyframes, "points": n_points}
    adj = {}
    for piv in ("diagonal", "partial"):
        t0 = time.perf_counter()
        a = bundle_adjust(keyframes, {}, ADJUST_FLOOR_M, RIGID_GATE, ADJUST_ITERATIONS,
                          pivoting=piv)
        out[f"{piv}_s"] = time.perf_counter() - t0
        out[f"{piv}_factor_nnz"] = a.factor_nnz
        adj[piv] = a
    a, b = adj["diagonal"], adj["partial"]
    out.update(unknowns=a.n_unknowns, iterations=a.iterations,
               partial_over_diagonal=out["partial_s"] / out["diagonal_s"],
               max_point_diff_m=max(float(np.abs(a.X_feat0[i] - b.X_feat0[i]).max())
                                    for i in a.X_feat0))
    return out


def bench_refilter(n_records: int = 3000, per_record: int = 16, seed: int = 0) -> dict:
    """The KF re-filter's work at one map adjustment late in a 300 s run: ``n_records``
    updates at 10 Hz, each a rigid fit of ``per_record`` points and a predict/update with
    the bias states; batched (``rigid_fits`` + ``TranslationalKF.filter_records``)
    against record by record (``rigid_fit`` + ``predict`` / ``update``), and the largest
    difference of the two final states."""
    from scipy.spatial.transform import Rotation

    from estimators.feature_frame import rigid_fit, rigid_fits
    from estimators.translational import TranslationalKF
    rng = np.random.default_rng(seed)
    n_rad_s = np.sqrt(3.986004418e14 / 6.7e6**3)
    t = 0.1 * np.arange(n_records)
    R_rec = Rotation.from_rotvec(np.outer(np.radians(5.0) * t, [0.3, 0.2, 1.0])).as_matrix()
    X = [rng.uniform(-1.0, 1.0, (per_record, 3)) for _ in t]
    B = [x @ r.T + [0.0, 0.0, 10.0] + rng.normal(0.0, 0.003, x.shape) for x, r in zip(X, R_rec)]
    w = [rng.uniform(0.5, 2.0, per_record) for _ in t]
    t0 = time.perf_counter()
    fits_b = rigid_fits(X, B, w)
    fit_batch_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fits_1 = [rigid_fit(x, b, ww) for x, b, ww in zip(X, B, w)]
    fit_one_s = time.perf_counter() - t0
    C = np.array([f[0].T for f in fits_b])        # eq. (17)'s C_t^o: any turning rotations
    z = np.array([0.05, -9.7, 0.1]) + rng.normal(0.0, 0.01, (n_records, 3))
    R = np.repeat((1e-4 * np.eye(3))[None], n_records, 0)
    kf = TranslationalKF(n_rad_s, 1e-8 * np.eye(9), 1e-4 * np.eye(3),
                         bias_sigma_m=0.004, bias_tau_s=20.0)
    x0, P0 = np.r_[0.0, -9.9, 0.0, 0, 0, 0, 0.1, 0.2, 0.3], 1e-2 * np.eye(9)
    t0 = time.perf_counter()
    f = kf.filter_records(kf.start(t[0], x0, P0), t, z, C, R, C)
    kf_batch_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    s = kf.start(t[0], x0, P0)
    for k in range(n_records):
        if t[k] > s.t:
            s = kf.predict(s, t[k] - s.t)
        s = kf.update(s, z[k], C[k], R[k])[0]
    kf_one_s = time.perf_counter() - t0
    return {"records": n_records, "points_per_record": per_record,
            "fits_batch_s": fit_batch_s, "fits_one_by_one_s": fit_one_s,
            "fits_ratio": fit_one_s / fit_batch_s,
            "fits_max_diff": max(float(np.abs(a[0] - b[0]).max())
                                 for a, b in zip(fits_b, fits_1)),
            "kf_batch_s": kf_batch_s, "kf_one_by_one_s": kf_one_s,
            "kf_ratio": kf_one_s / kf_batch_s,
            "kf_max_state_diff": float(max(np.abs(f.x - s.x).max(),
                                           np.abs(f.beta - s.beta).max()))}


def run_bench(scn: Scenario, resolution: int = 512, spp: int = 16, pairs: int = 3,
              out: Path | None = None, echo=print, log=lambda msg: None) -> dict:
    """Measure everything, print the table (``echo``), optionally write JSON to ``out``;
    ``log`` gets a line as each stage starts (the CLI's stderr)."""
    log(f"bench: synthetic run, {scn.run.duration_s:g} s")
    res = {"synthetic": bench_synthetic(scn)}
    log(f"bench: render, {pairs} pairs at {resolution}² {spp} spp, and the front end")
    res["render"] = bench_render(scn, resolution, spp, pairs)
    other = "multijitter" if scn.render.sampler == "independent" else "independent"
    log(f"bench: render with the {other} sampler")
    try:
        res["render_other_sampler"] = bench_render(scn, resolution, spp, pairs, sampler=other)
    except ScenarioError as exc:          # a count the other sampler's strata cannot hold
        res["render_other_sampler"] = {"sampler": other, "skipped": str(exc)}
    log("bench: map adjustment, diagonal against partial pivoting")
    res["map_adjust"] = bench_map_adjust()
    log("bench: KF re-filter, batched against one by one")
    res["refilter"] = bench_refilter()
    res["peak_rss_mb"] = _peak_rss_mb()
    s, r = res["synthetic"], res["render"]
    rows = [
        (f"synthetic run, {scn.run.duration_s:g} s at {scn.run.camera_rate_hz:g} Hz",
         f"{s['wall_s']:.2f} s", f"{s['frames_per_s']:.0f} frames/s"),
        ("  of which back end", f"{s['estimation_s']:.2f} s",
         f"{s['estimation_s'] / s['wall_s']:.0%} of the run"),
        (f"render, first pair {r['resolution_px']}² {r['spp']} spp", f"{r['first_pair_s']:.2f} s",
         f"{r['first_over_steady']:.1f}x a later pair"),
        ("render, later pair", f"{r['pair_s']:.2f} s",
         f"{r['kernels_compiled_after_first_pair']} kernels compiled after the first"),
        ("front end, per pair", f"{r['front_end_pair_s']:.3f} s",
         f"{r['front_end_pair_s'] / r['pair_s']:.2f}x the render"),
    ]
    o = res["render_other_sampler"]
    if "skipped" in o:
        rows.append((f"render, {o['sampler']} sampler", "skipped", o["skipped"]))
    else:
        rows.append((f"render, later pair, {o['sampler']} sampler", f"{o['pair_s']:.2f} s",
                     f"{o['pair_s'] / r['pair_s']:.2f}x the {r['sampler']} sampler"))
    m, f = res["map_adjust"], res["refilter"]
    rows += [
        (f"map adjustment, {m['keyframes']} keyframes, {m['unknowns']} unknowns",
         f"{m['diagonal_s']:.2f} s", f"diagonal pivots, {m['diagonal_factor_nnz'] / 1e6:.2f} M "
         f"in L+U, {m['iterations']} steps"),
        ("  with partial pivoting", f"{m['partial_s']:.2f} s",
         f"{m['partial_over_diagonal']:.1f}x, {m['partial_factor_nnz'] / 1e6:.2f} M in L+U, "
         f"points within {m['max_point_diff_m']:.0e} m"),
        (f"KF re-filter, {f['records']} records: rigid fits", f"{f['fits_batch_s']:.3f} s",
         f"batched; one by one {f['fits_one_by_one_s']:.2f} s ({f['fits_ratio']:.0f}x)"),
        ("  predict/update", f"{f['kf_batch_s']:.3f} s",
         f"one loop; per record {f['kf_one_by_one_s']:.2f} s ({f['kf_ratio']:.1f}x), "
         f"states within {f['kf_max_state_diff']:.0e}"),
    ]
    rows.append(("peak memory (RSS)", f"{res['peak_rss_mb']:.0f} MB", ""))
    w = max(len(a) for a, _, _ in rows)
    for a, b, c in rows:
        echo(f"{a:<{w}}  {b:>10}  {c}")
    if out is not None:
        from pipeline.io import write_text
        write_text(out, json.dumps(res, indent=2) + "\n")
    return res
