"""``satpose bench``: the performance table, every figure measured side by side in one run.

Stages: the synthetic 300 s paper run (truth, measurer, back end), one rendered stereo pair
(first pair with kernel compilation against later pairs, and the kernels compiled after the
first), the front end on those images, and the same pairs with the other pixel sampler
(``render.sampler``: independent against multijitter, notes §21).  Ratios are taken inside
this one run, so a noisy shared machine shifts numerator and denominator alike.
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
    front = FrontEnd(camera_json(renderer, scn), rng=np.random.default_rng(0))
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


def run_bench(scn: Scenario, resolution: int = 512, spp: int = 16, pairs: int = 3,
              out: Path | None = None, echo=print) -> dict:
    """Measure everything, print the table, optionally write JSON to ``out``."""
    res = {"synthetic": bench_synthetic(scn)}
    res["render"] = bench_render(scn, resolution, spp, pairs)
    other = "multijitter" if scn.render.sampler == "independent" else "independent"
    try:
        res["render_other_sampler"] = bench_render(scn, resolution, spp, pairs, sampler=other)
    except ScenarioError as exc:          # a count the other sampler's strata cannot hold
        res["render_other_sampler"] = {"sampler": other, "skipped": str(exc)}
    res["peak_rss_mb"] = _peak_rss_mb()
    s, r = res["synthetic"], res["render"]
    rows = [
        ("synthetic run, 300 s at 10 Hz", f"{s['wall_s']:.2f} s", f"{s['frames_per_s']:.0f} frames/s"),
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
    rows.append(("peak memory (RSS)", f"{res['peak_rss_mb']:.0f} MB", ""))
    w = max(len(a) for a, _, _ in rows)
    for a, b, c in rows:
        echo(f"{a:<{w}}  {b:>10}  {c}")
    if out is not None:
        from pipeline.io import write_text
        write_text(out, json.dumps(res, indent=2) + "\n")
    return res
