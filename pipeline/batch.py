"""Batch studies: one sweep file -> many runs, in parallel worker processes, resumable.

A sweep file (TOML) names a base scenario and the cases to run::

    config = "../scenes/paper2014.toml"   # base scenario, relative to the sweep file
    mode = "synthetic"                     # or "rendered"
    outputs = "metrics"                    # per case: "metrics" (metrics.json) or "report"
                                           # (metrics, figures and report.md)

    [set]                                  # overrides applied to every case
    "run.duration_s" = 60

    [grid]                                 # every combination of these values
    "run.seed" = [1, 2, 3]
    "estimation.measurement_noise" = ["paper", "propagated"]

    [[case]]                               # and/or explicit cases (name optional)
    name = "dim-sensor"
    "render.sensor.read_noise_e" = 20.0

A rendered sweep may add ``images = "DIR"`` (relative to the sweep file): every case then
estimates from the images of that render (``satpose run --images``), which must hold every
frame of every case and be of the cases' image part (a case that renders other images is
refused before anything runs): a study of the front end or the estimators on one
rendered sequence, which renders nothing.  ``measurements = "DIR"`` instead takes a
rendered run's front-end output (``satpose run --measurements``): the cases may differ from
that run only in [estimation] and [evaluation], and only the back end runs — a study of the
estimators that neither renders nor runs the front end.

Cases are the grid's combinations (the first key varies slowest) followed by the explicit
cases; each runs into ``OUT/<name>/`` (default name ``case-NNN``) with
:func:`pipeline.run.run_scenario`.  ``OUT/cases.csv`` lists every case's overrides,
``OUT/summary.csv`` and ``OUT/summary.md`` its status, wall time and headline metrics
(:data:`SUMMARY_METRICS`), and the value of every scenario key that differs between cases
(:func:`sweep_keys`; summary.md lists the keys shared by all cases once, above its table).
``wall_s`` is the run's, from its timing.json (as its metrics.json and report give it);
``wall_with_report_s`` adds the metrics/report step (timing.json's ``report_s``).  Every
case is validated before anything runs (a bad key names the sweep file, the case and the
key).  A case whose directory already holds its
metrics.json for the same scenario is not run again; an interrupted case starts again
(a rendered one resumes its images frame by frame).  A case that fails is recorded with its
error and the others go on.

Workers: rendered cases render with Mitsuba's LLVM backend, which would use every core in
every process, so each worker gets ``max(1, cores // workers)`` drjit threads
(processes × threads ≤ cores).

Several machines: with ``scheduler`` (a dask.distributed scheduler's address, the
``dist`` extra) the cases go to that scheduler's workers instead.  Each case runs with
its run directory's absolute path, so every worker must see ``OUT`` at that path (a
shared disk).  Each worker runs one case at a time (one task thread, checked); a rendered
case gets ``max(1, cores // workers)`` drjit threads of its machine and the scheduler's
workers there.  The summary is written here, as cases finish.  Interrupted (Ctrl-C,
SIGTERM), the batch cancels its queued cases and kills the workers still running one
(dask cannot stop a running task); a worker under a nanny, ``dask worker``'s default, comes
back at once, so no case goes on writing into ``OUT`` behind a rerun.  One started with
``--no-nanny`` cannot be stopped from here: the batch names it.
"""

from __future__ import annotations

import itertools
import json
import os
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

from pipeline.io import (RunFileError, error_text, read_json, remove_stale_temporaries,
                         write_text)
from pipeline.run import (check_group_dir, check_images_from, check_measurements_from,
                          check_resumable, differing_keys, resolve, scenario_unreadable)
from pipeline.signals import stopped_by_signal
from scenes.config import Scenario, ScenarioError, flatten_overrides, load_scenario

SWEEP_KEYS = {"config", "mode", "outputs", "set", "grid", "case", "images", "measurements"}

# (column, dotted path in metrics.json, index into a list value or None)
SUMMARY_METRICS: list[tuple[str, str, int | None]] = [
    *[(f"com_err_final_{a}_mm", "translation.com_err_final_mm", i) for i, a in enumerate("xyz")],
    ("converged_s", "translation.converged_s", None),
    ("kf_nees_mean", "translation.nees_mean", None),
    *[(f"{f}_att_err_max_{a}_deg", f"rotation.{f}.attitude_err_max_deg", i)
      for f in ("ekf", "ukf") for i, a in enumerate("xyz")],
    *[(f"{f}_omega_err_max_{a}_deg_s", f"rotation.{f}.omega_err_max_deg_s", i)
      for f in ("ekf", "ukf") for i, a in enumerate("xyz")],
    ("ekf_nees_mean", "rotation.ekf.nees_mean", None),
    ("ukf_nees_mean", "rotation.ukf.nees_mean", None),
    ("pixel_err_rms_px", "front_end.pixel_err_rms_px", None),
    ("false_match_rate", "front_end.false_match_rate", None),
    ("frames_fewer_than_3", "front_end.frames_with_fewer_than_3_features", None),
]


@dataclass(frozen=True)
class Case:
    """One run of a sweep: its directory name, overrides and validated scenario."""
    name: str
    overrides: dict
    scenario: Scenario


@dataclass(frozen=True)
class Sweep:
    path: Path
    mode: Literal["synthetic", "rendered"]
    outputs: Literal["metrics", "report"]
    cases: list[Case]
    images: Path | None = None     # the render every case estimates from ("images")
    # the rendered run whose front-end output every case estimates from ("measurements")
    measurements: Path | None = None


def _sweep_dir(data: dict, key: str, whose: str, mode: str, path: Path) -> Path | None:
    """The directory a rendered sweep's ``key`` ("images", "measurements") names, relative
    to the sweep file ``path``, or None where the key is not given; a ScenarioError naming
    the file and key when it is no path or the sweep is not rendered."""
    value = data.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise _err(path, f"key '{key}'", f"must be a directory's path ({whose}, relative to "
                   f"the sweep file)")
    if mode != "rendered":
        raise _err(path, f"key '{key}'", "only with mode = \"rendered\" (a synthetic case "
                   "measures without images)")
    return Path(value) if Path(value).is_absolute() else path.parent / value


def _err(path: Path, where: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{path}: {where}: {msg}")


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file and every case's scenario (ScenarioError names the
    file, the case and the key)."""
    from pipeline.frontend.config import front_end_config   # (cv2: not for --help)
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{path}: sweep file not found") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a text (UTF-8) file; a sweep is a .toml file "
                            f"(README, 'satpose batch')") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read sweep file: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    unknown = set(data) - SWEEP_KEYS
    if unknown:
        raise _err(path, f"key '{sorted(unknown)[0]}'",
                   f"unknown sweep key (expected {', '.join(sorted(SWEEP_KEYS))})")
    if "config" not in data:
        raise _err(path, "key 'config'", "missing: the base scenario file, e.g. "
                   "config = \"scenes/paper2014.toml\" (relative to the sweep file)")
    mode = data.get("mode", "synthetic")
    if mode not in ("synthetic", "rendered"):
        raise _err(path, "key 'mode'", f"must be \"synthetic\" or \"rendered\", got {mode!r}")
    outputs = data.get("outputs", "metrics")
    if outputs not in ("metrics", "report"):
        raise _err(path, "key 'outputs'", f"must be \"metrics\" or \"report\", got {outputs!r}")
    base_path = Path(data["config"])
    if not base_path.is_absolute():
        base_path = path.parent / base_path
    if not base_path.is_file():
        raise _err(path, "key 'config'", f"{base_path}: no such scenario file (the path is "
                   f"relative to the sweep file; e.g. config = \"scenes/paper2014.toml\" "
                   f"for a sweep in the repository root)")
    base = load_scenario(base_path)
    common = data.get("set", {})
    grid = data.get("grid", {})
    explicit = data.get("case", [])
    for key, table in (("set", common), ("grid", grid)):
        if not isinstance(table, dict):
            raise _err(path, f"[{key}]", "must be a table of dotted scenario keys")
    if not isinstance(explicit, list) or not all(isinstance(c, dict) for c in explicit):
        raise _err(path, "[[case]]", "must be an array of tables")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise _err(path, f"[grid] key '{key}'", "must be a non-empty list of values")
    for where, table in [("[set]", common), ("[grid]", grid)] + [
            (f"[[case]] #{j + 1}", c) for j, c in enumerate(explicit)]:
        meta = sorted(k for k in flatten_overrides(table) if k.split(".")[0] == "meta")
        if meta:
            raise _err(path, f"{where} key '{meta[0]}'", "the [meta] block is what satpose "
                       "records about a run, not a setting; the mode is the sweep's 'mode'")
    both = sorted(set(flatten_overrides(common)) & set(flatten_overrides(grid)))
    if both:
        raise _err(path, f"key '{both[0]}'", "in [set] and in [grid]; the grid's values "
                   "would replace the [set] one: keep it in one of them")
    raw: list[tuple[str | None, str, dict]] = []
    keys = list(grid)
    if keys:
        for combo in itertools.product(*(grid[k] for k in keys)):
            raw.append((None, "grid " + ", ".join(f"{k}={v!r}" for k, v in zip(keys, combo)),
                        dict(zip(keys, combo))))
    for j, c in enumerate(explicit):
        over = {k: v for k, v in c.items() if k != "name"}
        raw.append((c.get("name"), f"[[case]] #{j + 1}", over))
    if not raw:
        raw.append((None, "[set]" if common else "the base scenario", {}))
    cases, names = [], set()
    for i, (name, where, over) in enumerate(raw):
        name = str(name) if name is not None else f"case-{i:03d}"
        if not name or "/" in name or name.startswith(".") or name in names:
            raise _err(path, where, f"case name {name!r} must be unique, without '/' and "
                       "not start with '.'")
        names.add(name)
        # dotted first: a case's run.seed must not drop a [set] run.duration_s
        overrides = {**flatten_overrides(common), **flatten_overrides(over)}
        try:
            scn = base.with_overrides("the case's keys", **overrides) if overrides else base
            front_end_config(scn.frontend)    # the [frontend] names: the front end's
        except ScenarioError as exc:
            raise _err(path, where, str(exc)) from None
        fe_keys = [k for k in overrides if k.startswith("frontend.")]
        if fe_keys and mode != "rendered":
            raise _err(path, where, f"{fe_keys[0]}: a synthetic sweep has no front end, so "
                       f"its cases would not differ; sweep it with mode = \"rendered\"")
        cases.append(Case(name, overrides, scn))
    images = _sweep_dir(data, "images", "a render's", mode, path)
    if images is not None:
        for case, (_, where, _) in zip(cases, raw):
            check_images_from(resolve(case.scenario, mode), images, None,
                              f"{path}: {where}: key 'images' ({images})", in_sweep=True)
    measurements = _sweep_dir(data, "measurements", "a rendered run's", mode, path)
    if measurements is not None:
        if images is not None:
            raise _err(path, "keys 'images' and 'measurements'", "give one of them (the "
                       "cases on a run's measurements take its images with them)")
        for case, (_, where, _) in zip(cases, raw):
            check_measurements_from(resolve(case.scenario, mode), measurements, None,
                                    f"{path}: {where}: key 'measurements' ({measurements})")
    return Sweep(path, mode, outputs, cases, images, measurements)


def _scenario_value(scn: Scenario, key: str):
    if key.startswith("frontend."):     # a case that leaves it unset has the default
        from pipeline.frontend.config import front_end_config
        return getattr(front_end_config(scn.frontend), key.split(".", 1)[1])
    node = scn
    for part in key.split("."):
        node = getattr(node, part)
    return node


def sweep_keys(sweep: Sweep) -> tuple[list[str], dict]:
    """The dotted scenario keys the cases set: those whose (validated) value differs between
    cases, in the order the sweep first sets them, and key -> value of those equal in all."""
    keys = list(dict.fromkeys(k for c in sweep.cases for k in c.overrides))
    varying, common = [], {}
    for key in keys:
        values = [_scenario_value(c.scenario, key) for c in sweep.cases]
        if all(repr(v) == repr(values[0]) for v in values):
            common[key] = values[0]
        else:
            varying.append(key)
    return varying, common


def _short_names(keys: list[str], taken: set[str]) -> dict[str, str]:
    """Key -> its shortest dotted tail that no other key ends in and no column in taken is
    (``camera.pixel_noise_px`` -> ``pixel_noise_px``, ``orbit.target.mean_anomaly_deg`` ->
    ``target.mean_anomaly_deg`` beside the chaser's)."""
    names = {}
    for key in keys:
        parts = key.split(".")
        for n in range(1, len(parts) + 1):
            short = ".".join(parts[-n:])
            if short not in taken and not any(
                    k != key and (k == short or k.endswith("." + short)) for k in keys):
                break
        names[key] = short
    return names


BATCH_FILES = ("cases.csv", "summary.csv", "summary.md")


def _finished(case: Case, mode: str, run_dir: Path,
              measurements: Path | None = None, outputs: str = "metrics") -> dict | None:
    """This case's finished run in run_dir as a done status (with the times of the run that
    did it), or None: no metrics.json, no ``report_s`` in timing.json (written last, once
    the metrics or report step is through: a step cut short leaves the run unfinished), no
    report.md where ``outputs`` is "report", another scenario, measurements of another run than
    the sweep's ``measurements`` (or a front end's own where the sweep names one, and the
    other way round: [meta] ``measurements_from``), or a run file that does not read
    (metrics.json, timing.json, or one the evaluation reads, labels.json aside:
    :func:`load_run`; cut short or edited: the case runs again)."""
    from pipeline.evaluate import load_run
    if not (run_dir / "metrics.json").is_file() or not (run_dir / "timing.json").is_file():
        return None
    if outputs == "report" and not (run_dir / "report.md").is_file():
        return None
    try:
        there = load_scenario(run_dir / "scenario.toml")
    except ScenarioError:
        return None
    if differing_keys(there, resolve(case.scenario, mode)):
        return None
    made = there.meta.measurements_from
    if (made == "") != (measurements is None) or (
            made and Path(made).resolve() != Path(measurements).resolve()):
        return None
    try:
        read_json(run_dir / "metrics.json")
        timing = read_json(run_dir / "timing.json")
        load_run(run_dir, with_labels=False)    # labels.json: ~80 MB at 3001 frames
    except RunFileError:
        return None
    if not isinstance(timing, dict) or "report_s" not in timing:
        return None
    wall, report = timing.get("wall_s"), timing.get("report_s")
    return {"status": "done", "wall_s": wall, "error": "",
            "wall_with_report_s": None if wall is None or report is None else wall + report}


def _worker_init(threads: int, rendered: bool) -> None:
    if rendered:
        import drjit as dr
        dr.set_thread_count(threads)


def _pool_worker_init(threads: int, rendered: bool) -> None:
    """A local ``--workers`` process: :func:`_worker_init`, and tqdm's lock a thread lock.

    tqdm otherwise makes a multiprocessing lock in each worker, which the shared resource
    tracker reports as a leaked semaphore when an interrupted batch terminates the worker.
    """
    import threading

    from tqdm import tqdm
    tqdm.set_lock(threading.RLock())
    _worker_init(threads, rendered)


def run_case(case: Case, mode: str, outputs: str, run_dir: Path,
             images: Path | None = None, measurements: Path | None = None) -> dict:
    """Run one case (in a worker process; ``images``: the sweep's render, whose images it
    estimates from; ``measurements``: the rendered run whose front-end output it estimates
    from); returns its summary row's status fields: the run's wall_s
    (timing.json's, as metrics.json and the report give it) and
    wall_with_report_s, with the metrics/report step (recorded as timing.json's report_s,
    as ``satpose run`` does); a failed case's wall_s is the time until it failed."""
    from pipeline.evaluate import compute_metrics, json_safe, run_series
    from pipeline.io import write_json
    from pipeline.report import build_report
    from pipeline.run import run_scenario
    t0 = time.perf_counter()
    timing = {}
    # a stale metrics.json (an earlier scenario of this case) must not mark a run that is
    # interrupted from here on as done
    (run_dir / "metrics.json").unlink(missing_ok=True)
    try:
        timing = run_scenario(case.scenario, mode, run_dir, progress=False, report=False,
                              source=f"batch case {case.name}", images_from=images,
                              measurements_from=measurements)
        t1 = time.perf_counter()
        if outputs == "report":
            build_report(run_dir)
        else:
            run, s, assoc = run_series(run_dir)
            write_json(run_dir / "metrics.json", json_safe(compute_metrics(run, s, assoc)))
        timing["report_s"] = time.perf_counter() - t1
        write_json(run_dir / "timing.json", timing)
        return {"status": "done", "wall_s": timing["wall_s"], "error": "",
                "wall_with_report_s": timing["wall_s"] + timing["report_s"]}
    except BaseException as exc:                   # recorded; the batch goes on
        (run_dir / "metrics.json").unlink(missing_ok=True)
        if not isinstance(exc, Exception) or stopped_by_signal(exc):
            raise                                  # Ctrl-C (inside mi.render: drjit's error)
        return {"status": "failed", "wall_s": time.perf_counter() - t0,
                "error": error_text(exc),
                "wall_with_report_s": None}


def _metric(m: dict, path: str, index: int | None):
    node = m
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    if index is not None:
        node = node[index] if isinstance(node, list) and len(node) > index else None
    return node


def summary_rows(sweep: Sweep, out_dir: Path, status: dict[str, dict],
                 varying: list[str]) -> list[dict]:
    """One row per case: name, status, wall time, error, :data:`SUMMARY_METRICS`, then
    wall_with_report_s and the case's value of each key of ``varying`` (:func:`sweep_keys`'
    keys that differ between cases; column: the dotted key)."""
    rows = []
    for case in sweep.cases:
        st = status.get(case.name, {"status": "pending", "wall_s": None, "error": ""})
        row = {"case": case.name, "status": st["status"], "wall_s": st["wall_s"],
               "error": st["error"]}
        mpath = out_dir / case.name / "metrics.json"
        m = read_json(mpath) if st["status"] == "done" and mpath.is_file() else {}
        for col, path, idx in SUMMARY_METRICS:
            row[col] = _metric(m, path, idx)
        row["wall_with_report_s"] = st.get("wall_with_report_s")
        for key in varying:
            row[key] = _scenario_value(case.scenario, key)
        rows.append(row)
    return rows


def _csv(rows: list[dict]) -> str:
    import csv
    import io
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows({k: _toml_value(v) for k, v in r.items()} for r in rows)
    return buf.getvalue()


def _toml_value(v):
    """A summary cell as the sweep file writes the value: [64, 64], true; "" for None."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(str(_toml_value(x)) for x in v) + "]"
    return v


def _markdown(sweep: Sweep, rows: list[dict], varying: list[str], common: dict) -> str:
    cols = ["status", "wall_s", "wall_with_report_s", "com_err_final_x_mm",
            "com_err_final_y_mm", "com_err_final_z_mm", "ukf_att_err_max_x_deg",
            "ukf_att_err_max_y_deg", "ukf_att_err_max_z_deg", "ukf_nees_mean", "kf_nees_mean"]
    if sweep.mode == "rendered":
        cols += ["pixel_err_rms_px", "false_match_rate"]
    short = _short_names(varying, {"case", *cols})
    cols = ["case", *varying, *cols]

    def fmt(v):
        if v is None or v == "":
            return "—"
        if isinstance(v, (list, tuple, bool)):        # as the sweep file writes it
            return str(_toml_value(v))
        return f"{v:.4g}" if isinstance(v, float) else str(v)
    n = len(rows)
    lines = [f"# Batch {sweep.path.name} ({sweep.mode}, {n} case{'s' * (n != 1)})", "",
             "Attitude errors: max over the scenario's rotation window; metrics.json of each "
             "case holds every figure.  wall_s: the run, as its metrics.json and report give "
             "it; wall_with_report_s: the run and its metrics/report.", ""]
    if sweep.images is not None:
        lines += [f"Images: those of {sweep.images} (the sweep's images: its cases render "
                  f"nothing).", ""]
    if sweep.measurements is not None:
        lines += [f"Measurements: those of {sweep.measurements} (the sweep's measurements: "
                  f"its cases neither render nor run the front end).", ""]
    if common:
        lines += ["All cases: " + ", ".join(f"{k} = {fmt(v)}" for k, v in common.items()), ""]
    lines += ["| " + " | ".join(short.get(c, c) for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        lines += ["", "Failed cases:", ""] + [f"- {r['case']}: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


def write_summary(sweep: Sweep, out_dir: Path, status: dict[str, dict]) -> list[dict]:
    varying, common = sweep_keys(sweep)
    rows = summary_rows(sweep, out_dir, status, varying)
    write_text(out_dir / "summary.csv", _csv(rows))
    write_text(out_dir / "summary.md", _markdown(sweep, rows, varying, common))
    return rows


_WORKER_THREADS_SET = False
SCHEDULER_TIMEOUT_S = 10.0         # to connect to a --scheduler before saying it cannot


class SchedulerError(Exception):
    """A --scheduler that cannot be used (no package, no answer), with the fix."""


def run_on_worker(case: Case, mode: str, outputs: str, run_dir: Path,
                  per_host: dict[str, int] | None = None, stop: str | None = None,
                  images: Path | None = None, measurements: Path | None = None) -> dict:
    """:func:`run_case` on a dask worker (of one task thread: :func:`_check_workers`);
    a rendered case gets its machine's cores over the workers on that machine
    (``per_host``: host -> workers, from the scheduler) as drjit threads, set once per
    process.  ``stop``: the name of the batch's dask Event; once it is set (the batch was
    interrupted) a case that has not started does not start, even if its task's cancel
    has not reached this worker yet."""
    global _WORKER_THREADS_SET
    if stop is not None:
        from distributed import Event
        if Event(stop).is_set():
            return {"status": "stopped", "wall_s": None, "error": "the batch was stopped",
                    "wall_with_report_s": None}
    if mode == "rendered" and measurements is None and not _WORKER_THREADS_SET:
        from distributed import get_worker
        share = (per_host or {}).get(_host(get_worker().address), 1)
        _worker_init(max(1, (os.cpu_count() or 1) // max(1, share)), True)
        _WORKER_THREADS_SET = True
    return run_case(case, mode, outputs, run_dir, images, measurements)


def _host(address: str) -> str:
    from urllib.parse import urlparse
    return urlparse(address).hostname or address


def _check_workers(client, address: str) -> dict[str, int]:
    """host -> workers of the scheduler; SchedulerError when it has none within the
    timeout, or one runs several tasks at once (a case draws figures with matplotlib and
    selects Mitsuba's variant, process-wide state: one task per worker process)."""
    try:
        client.wait_for_workers(1, timeout=SCHEDULER_TIMEOUT_S)
    except (TimeoutError, OSError) as exc:
        raise SchedulerError(f"--scheduler {address}: no worker joined it within "
                             f"{SCHEDULER_TIMEOUT_S:g} s ({type(exc).__name__}); start "
                             f"'dask worker {address} --nthreads 1' on the machines") from None
    threads = client.nthreads()
    many = {w: n for w, n in threads.items() if n > 1}
    if many:
        w, n = next(iter(many.items()))
        raise SchedulerError(f"--scheduler {address}: worker {w} runs {n} tasks at once; a "
                             f"case uses the machine's cores itself and keeps process-wide "
                             f"state, so start the workers with --nthreads 1 (and "
                             f"--nworkers for several per machine)")
    per_host: dict[str, int] = {}
    for w in threads:
        per_host[_host(w)] = per_host.get(_host(w), 0) + 1
    return per_host


def _executing(keys: set[str], dask_worker=None) -> tuple[bool, bool]:
    """On a worker (``Client.run``): whether its task thread runs one of ``keys``, a
    cancelled one included, and whether a nanny watches it."""
    return (any(ts.key in keys for ts in dask_worker.state.executing),
            bool(dask_worker.nanny))


STOP_PROBE_DELAY_S = 1.0          # before asking the workers a second time what they run


def _kill_worker(dask_worker=None) -> int:
    """On a nanny (``Client.run(..., nanny=True)``): kill its worker process at once (a
    graceful close would wait for the running case), which the nanny then starts again.
    Returns the killed process's pid."""
    import signal
    pid = dask_worker.process.process.pid
    os.kill(pid, signal.SIGKILL)
    return pid


def _stop_running(client, keys: set[str],
                  log: Callable[[str], None] = lambda msg: None) -> list[str]:
    """Cancel ``keys`` and stop the workers still running one of them: a cancelled task
    runs on to its end in the worker's thread, and a case of a batch that has been
    stopped must not go on writing into its directory behind the rerun (files are written
    whole and renamed, so a killed case leaves nothing half-written).  A worker under a
    nanny is killed and started again by it; one without cannot be stopped from here,
    and ``log`` names it.  Returns the stopped workers."""
    client.cancel(list(keys))
    stopped, alone = [], set()
    for probe in range(2):         # again after a moment: a task sent just before the cancel
        if probe:
            time.sleep(STOP_PROBE_DELAY_S)
        try:
            state = {w: s for w, s in client.run(_executing, keys, on_error="return").items()
                     if isinstance(s, (tuple, list)) and s[0]}    # an exception: gone
        except Exception as exc:                # the scheduler itself is gone
            log(f"could not ask the workers what they run ({type(exc).__name__}: {exc})")
            break
        nanny = [w for w, (_, watched) in state.items() if watched and w not in stopped]
        alone |= {w for w, (_, watched) in state.items() if not watched}
        if nanny:
            log(f"stopping {len(nanny)} running case(s): restarting worker(s) "
                f"{', '.join(nanny)}")
            try:
                done = client.run(_kill_worker, workers=nanny, nanny=True, on_error="return")
            except Exception as exc:            # a worker left between the two calls
                done = {w: exc for w in nanny}
            failed = [w for w in nanny if not isinstance(done.get(w), int)]
            if failed:
                log(f"could not kill worker(s) {', '.join(failed)}: stop them before "
                    f"rerunning the batch")
            stopped += [w for w in nanny if w not in failed]
    if alone:
        log(f"worker(s) {', '.join(sorted(alone))} run without a nanny, so their case runs "
            f"on to its end: stop them, or wait for it, before rerunning the batch")
    return stopped


def _client(address: str):
    """A dask.distributed Client on ``address``, or SchedulerError naming what is missing."""
    try:
        from distributed import Client
    except ImportError:
        raise SchedulerError(f"--scheduler {address}: needs dask's distributed package; "
                            f"install it with pip install 'satpose[dist]'") from None
    try:
        return Client(address, timeout=SCHEDULER_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f"--scheduler {address}: no dask scheduler answers there "
                            f"({type(exc).__name__}: {exc}); start one with 'dask "
                            f"scheduler' and workers with 'dask worker {address}' on "
                            f"machines that see the batch directory") from None


def run_batch(sweep: Sweep, out_dir: str | Path, workers: int = 1,
              on_case: Callable[[str, dict], None] = lambda name, st: None,
              scheduler: str | None = None,
              log: Callable[[str], None] = lambda msg: None) -> list[dict]:
    """Run every case of ``sweep`` not already done into ``out_dir``; returns the summary
    rows (also written to summary.csv / summary.md after every finished case).  ``out_dir``
    must be new, empty or an earlier batch's (:func:`pipeline.run.check_group_dir`: its
    summary files, run directories of these or earlier cases, the sweep file itself).
    ``scheduler``: a dask.distributed scheduler's address; its workers run the cases
    (``workers`` is then theirs to set), each into ``out_dir``'s absolute path; ``log``
    says what an interrupted batch does about the cases still running there, and which
    temporaries of a killed run it removed (:func:`pipeline.io.remove_stale_temporaries`)."""
    out_dir = Path(out_dir)
    if scheduler is not None:            # before anything is written: it may not answer
        client = _client(scheduler)
        try:
            return _batch(sweep, out_dir, workers, on_case,
                          (client, _check_workers(client, scheduler), log), log)
        finally:
            client.close()
    return _batch(sweep, out_dir, workers, on_case, None, log)


def check_batch_dir(sweep: Sweep, out_dir: Path) -> None:
    """ScenarioError unless ``out_dir`` is new, empty or an earlier batch's
    (:func:`pipeline.run.check_group_dir`): its summary files, run directories of these or
    earlier cases, the sweep file itself."""
    names = {c.name for c in sweep.cases}
    own = Path(sweep.path).resolve()              # a sweep file kept beside its results
    check_group_dir(out_dir, "batch", lambda p: p.name in BATCH_FILES or p.resolve() == own or (
        p.is_dir() and (p.name in names or (p / "scenario.toml").is_file())))


def _batch(sweep: Sweep, out_dir: Path, workers: int, on_case, dask,
           log: Callable[[str], None]) -> list[dict]:
    """:func:`run_batch` once a scheduler, if any, answered: ``dask`` (client, host ->
    workers, log) or None for the local pool."""
    check_batch_dir(sweep, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out_dir, log)   # all cases': a done one is not run again
    write_text(out_dir / "cases.csv", _csv([{"case": c.name,
                                             "overrides": json.dumps(c.overrides, sort_keys=True)}
                                            for c in sweep.cases]))
    status: dict[str, dict] = {}
    todo, unreadable = [], []
    for case in sweep.cases:
        run_dir = out_dir / case.name
        done = _finished(case, sweep.mode, run_dir, sweep.measurements, sweep.outputs)
        if done is not None:
            status[case.name] = done
            on_case(case.name, {**status[case.name], "status": "skipped (done)"})
        else:
            if scenario_unreadable(run_dir):
                unreadable.append(case)
                continue
            if sweep.images is not None:       # (its frames were checked with the sweep)
                check_images_from(resolve(case.scenario, sweep.mode), sweep.images, run_dir,
                                  f"{sweep.path}: case {case.name}: key 'images' "
                                  f"({sweep.images})", in_sweep=True)
            elif sweep.measurements is not None:
                check_measurements_from(resolve(case.scenario, sweep.mode), sweep.measurements,
                                        run_dir, f"{sweep.path}: case {case.name}: key "
                                        f"'measurements' ({sweep.measurements})")
            elif (run_dir / "images").is_dir() and not (run_dir / "images").is_symlink():
                check_resumable(resolve(case.scenario, sweep.mode), run_dir)
            todo.append(case)
    if unreadable:
        one = len(unreadable) == 1
        raise ScenarioError(
            f"{', '.join(str(out_dir / c.name) for c in unreadable)}: "
            f"{'its' if one else 'their'} scenario.toml does not read (cut short or edited?); "
            f"remove {'that directory' if one else 'those directories'} (a rendered case's "
            f"images go with it) and the same command runs case{'' if one else 's'} "
            f"{', '.join(c.name for c in unreadable)} again")
    rows = write_summary(sweep, out_dir, status)
    if status:
        log(f"{len(status)} of {len(sweep.cases)} case{'s' * (len(sweep.cases) != 1)} "
            f"already done in {out_dir} and kept, "
            f"not run again: {', '.join(list(status)[:5])}"
            + (f" and {len(status) - 5} more" if len(status) > 5 else ""))
    if not todo:
        return rows
    if dask is not None:
        return _run_on_scheduler(sweep, out_dir, todo, status, on_case, *dask)
    workers = max(1, min(workers, len(todo)))
    threads = max(1, (os.cpu_count() or 1) // workers)
    rendered = sweep.mode == "rendered" and sweep.measurements is None   # drjit renders
    if workers == 1:
        if rendered:
            _worker_init(threads, rendered)
        for case in todo:
            status[case.name] = run_case(case, sweep.mode, sweep.outputs, out_dir / case.name,
                                         sweep.images, sweep.measurements)
            rows = write_summary(sweep, out_dir, status)
            on_case(case.name, status[case.name])
    else:
        import multiprocessing as mp
        ctx = mp.get_context("spawn")            # no forked drjit / OpenCV thread pools
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_pool_worker_init,
                                   initargs=(threads, rendered))
        try:
            futures = {pool.submit(run_case, c, sweep.mode, sweep.outputs, out_dir / c.name,
                                   sweep.images, sweep.measurements): c for c in todo}
            for fut in as_completed(futures):
                case = futures[fut]
                status[case.name] = fut.result()
                rows = write_summary(sweep, out_dir, status)
                on_case(case.name, status[case.name])
        except BaseException:
            # Ctrl-C or SIGTERM: stop now rather than run the queued cases to the end (a
            # rerun resumes: every finished case has its metrics.json)
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    return rows


def _run_on_scheduler(sweep: Sweep, out_dir: Path, todo: list[Case], status: dict,
                      on_case: Callable[[str, dict], None], client,
                      per_host: dict[str, int], log: Callable[[str], None]) -> list[dict]:
    """:func:`run_batch`'s cases on a dask scheduler's workers (:func:`run_on_worker`)."""
    from distributed import Event
    from distributed import as_completed as finished
    base = out_dir.resolve()
    futures = {}
    stop = Event(f"satpose-stop-{os.getpid()}-{time.time_ns()}", client=client)
    try:
        for c in todo:                      # pure=False: a rerun is a new task, not a cache
            fut = client.submit(run_on_worker, c, sweep.mode, sweep.outputs, base / c.name,
                                per_host, stop.name,
                                sweep.images.resolve() if sweep.images is not None else None,
                                (sweep.measurements.resolve()
                                 if sweep.measurements is not None else None),
                                pure=False,
                                key=f"satpose-{c.name}-{os.getpid()}-{time.time_ns()}")
            futures[fut] = c
        rows = write_summary(sweep, out_dir, status)
        for fut in finished(list(futures)):
            case = futures[fut]
            try:
                status[case.name] = fut.result()
            except Exception as exc:         # the worker died or the task could not run
                status[case.name] = {"status": "failed", "wall_s": None,
                                     "error": error_text(exc),
                                     "wall_with_report_s": None}
            if status[case.name]["status"] == "done" and \
                    not (base / case.name / "metrics.json").is_file():
                status[case.name] = {**status[case.name], "status": "failed",
                                     "error": f"the worker wrote {base / case.name} where "
                                              f"this machine cannot see it: --out must be "
                                              f"on a disk every worker shares, at the same "
                                              f"path"}
            rows = write_summary(sweep, out_dir, status)
            on_case(case.name, status[case.name])
    except BaseException:                     # Ctrl-C or SIGTERM: the rerun resumes
        try:
            stop.set()                      # no case starts from now on
        except Exception:                   # the scheduler is gone: nothing runs there
            pass
        _stop_running(client, {f.key for f in futures}, log)
        raise
    return rows
