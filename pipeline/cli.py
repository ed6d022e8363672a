"""The ``satpose`` command line.

Exit codes: 0 success, 1 a failure of the program or the machine (e.g. no usable LLVM),
2 bad input (scenario file, key, option) with one message naming it, 130 interrupted
(Ctrl-C) and 143 terminated (SIGTERM, e.g. a batch scheduler's kill); every command
resumes.  A user error never prints a traceback.
"""

from __future__ import annotations

import errno
import functools
import os
import signal
import sys
import threading
from pathlib import Path

import click

from pipeline import __version__
from pipeline.io import RunFileError
from pipeline.signals import SIGNALLED, interrupt_in
from scenes.config import (PAPER_SCENARIO, Scenario, ScenarioError, flatten_overrides,
                           load_scenario)

EXIT_BAD_INPUT = 2


class InputError(Exception):
    """A user error that is not a scenario-file error (bad run directory, option...)."""


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, as Ctrl-C is (files are written atomically)."""


def _on_sigterm(signum, frame):
    SIGNALLED.append(signum)
    raise _Terminated()


def _on_sigint(signum, frame):
    SIGNALLED.append(signum)
    raise KeyboardInterrupt()


def _stop_on_signal(term: bool) -> None:
    click.echo(f"\nsatpose: {'terminated' if term else 'interrupted'}; the same "
               f"command resumes", err=True)
    sys.exit(128 + signal.SIGTERM if term else 130)


# an OSError with one of these is a path the user named that cannot be used (exit 2);
# any other (a full disk, an I/O error) is the machine's (exit 1)
_PATH_ERRNOS = {errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.EACCES,
                errno.EPERM, errno.EROFS, errno.ENAMETOOLONG}


def _exit_on_user_error(exc: BaseException) -> None:
    """Exit with one message for a user error (:func:`_user_errors`); return otherwise."""
    if isinstance(exc, (ScenarioError, InputError, RunFileError)):
        click.echo(f"satpose: {exc}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    if isinstance(exc, OSError) and not os.environ.get("SATPOSE_DEBUG"):
        where = exc.filename if exc.filename is not None else ""
        what = exc.strerror or str(exc)
        click.echo(f"satpose: {where}: {what}" if where else f"satpose: {what}", err=True)
        sys.exit(EXIT_BAD_INPUT if exc.errno in _PATH_ERRNOS else 1)
    if isinstance(exc, RuntimeError) and "LLVM" in str(exc):
        click.echo(f"satpose: {exc}", err=True)
        sys.exit(1)


def _user_errors(fn):
    """Turn ScenarioError / InputError into one message and exit code 2, and an OSError
    (a path that cannot be read or written) into one message naming the path, exit 2 for
    the user's path and 1 for the machine (SATPOSE_DEBUG=1 shows the traceback).  After
    a SIGINT or SIGTERM, whatever the command then raised or returned, it exits 130 or
    143 (:data:`pipeline.signals.SIGNALLED`)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        SIGNALLED.clear()
        try:
            out = fn(*args, **kwargs)
        except BaseException as exc:
            stop = interrupt_in(exc)
            if stop is not None or SIGNALLED:   # files are written atomically: resumable
                _stop_on_signal(isinstance(stop, _Terminated) if stop is not None
                                else SIGNALLED[-1] == signal.SIGTERM)
            _exit_on_user_error(exc)
            raise
        if SIGNALLED:                           # its exception was swallowed on the way
            _stop_on_signal(SIGNALLED[-1] == signal.SIGTERM)
        return out
    return wrapper


def _parse_sets(pairs: tuple[str, ...]) -> dict:
    """--set KEY=VALUE pairs, VALUE in TOML syntax (e.g. render.resolution_px=[512,512])."""
    import tomllib
    over = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set {pair!r}: expected KEY=VALUE, e.g. run.seed=3")
        try:
            over[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as exc:
            if value.strip()[:1] in ("[", "{", '"', "'"):   # meant as an array, table, string
                raise InputError(f"--set {pair!r}: the value is not valid TOML ({exc}), "
                                 f"e.g. render.resolution_px=[512,512]") from None
            over[key.strip()] = value          # a bare string, e.g. estimation.attitude_method=quest
    return over


def _load(config: Path, duration: float | None, seed: int | None,
          sets: tuple[str, ...] = ()) -> Scenario:
    scn = load_scenario(config)
    over = flatten_overrides(_parse_sets(sets))
    meta = sorted(k for k in over if k == "meta" or k.startswith("meta."))
    if meta:
        raise InputError(f"--set {meta[0]}: the [meta] block is what satpose records about a "
                         f"run (version, mode, source), not a setting; the mode is --mode")
    for option, key, value in (("--duration", "run.duration_s", duration),
                               ("--seed", "run.seed", seed)):
        if value is None:
            continue
        if key in over and over[key] != value:
            raise InputError(f"{option} {value} and --set {key}={over[key]!r} disagree: "
                             f"give one of them")
        over[key] = value
    given = [o for o, v in (("--duration", duration), ("--seed", seed)) if v is not None]
    given += ["--set"] if sets else []
    source = f"{config} with {' / '.join(given)}" if given else str(config)
    scn = scn.with_overrides(source, **over) if over else scn
    from pipeline.frontend.config import front_end_config   # (cv2: not for --help)
    try:
        front_end_config(scn.frontend)        # its names are the front end's: checked here
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    return scn


def _log(msg: str) -> None:
    click.echo(f"satpose: {msg}", err=True)


def _check_windows(scn: Scenario, log, inertia: bool = True) -> None:
    """Say so when the run ends before an evaluation window starts (its statistics will be
    empty): the windows are the paper's 20 s / 50-300 s / 200-250 s unless the scenario
    sets them (evaluation.*); ``inertia``: the inertia window counts (not in montecarlo)."""
    ev, T = scn.evaluation, scn.run.duration_s
    windows = [("evaluation.convergence_s", ev.convergence_s),
               ("evaluation.rotation_window_s", ev.rotation_window_s[0])]
    if inertia:
        windows.append(("evaluation.inertia_window_s", ev.inertia_window_s[0]))
    late = [(key, start) for key, start in windows if start >= T]
    if late:
        fix = ", ".join(f"{key}={T / 2:g}" if key.endswith("convergence_s")
                        else f"{key}=[{T / 2:g},{T:g}]" for key, _ in late)
        log(f"run.duration_s = {T:g} s ends before "
            f"{', '.join(f'{key} from {start:g} s' for key, start in late)}: the statistics "
            f"over those windows (the report's tables, metrics.json) will be empty, while "
            f"the plots still show the whole run; set the windows with --set, e.g. {fix}")


class _Path(click.Path):
    """click.Path that refuses an empty value: Path("") is the current directory, so
    ``--out ""`` (an unset shell variable) would write a run into wherever one stands."""

    def convert(self, value, param, ctx):
        if isinstance(value, str) and not value.strip():
            self.fail("is empty; give a path (an unset shell variable?)", param, ctx)
        return super().convert(value, param, ctx)


config_opt = click.option("--config", "config", type=_Path(path_type=Path),
                          default=PAPER_SCENARIO, show_default=True,
                          help="scenario TOML file")
duration_opt = click.option("--duration", type=click.FloatRange(min=0, min_open=True),
                            default=None, metavar="S", help="override run.duration_s [s]")
seed_opt = click.option("--seed", type=int, default=None, metavar="N",
                        help="override run.seed")
set_opt = click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
                       help="override any scenario key (TOML value), repeatable")
out_opt = click.option("--out", type=_Path(path_type=Path, file_okay=False),
                       default=None, metavar="DIR", help="run directory (default under outputs/)")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="satpose")
def main():
    """satpose: stereo relative pose, mass-centre and inertia estimation of a tumbling
    non-cooperative satellite (Yu et al. 2014), with rendered images in the loop."""
    if threading.current_thread() is threading.main_thread():   # (not when embedded)
        signal.signal(signal.SIGTERM, _on_sigterm)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _on_sigint)     # (not when started ignoring it)


@main.command()
@config_opt
@click.option("--mode", type=click.Choice(["synthetic", "rendered"]), default="synthetic",
              show_default=True, help="measurement source")
@duration_opt
@seed_opt
@set_opt
@out_opt
@click.option("--images", "images_from", type=_Path(path_type=Path), default=None,
              metavar="DIR",
              help="rendered mode: estimate from the images of DIR (a 'satpose render' "
                   "directory, or a rendered run's), which must hold every frame of this "
                   "run; nothing is written there, and the run directory links to them")
@click.option("--measurements", "measurements_from", type=_Path(path_type=Path),
              default=None, metavar="DIR",
              help="rendered mode: estimate from the front end's output of the rendered run "
                   "DIR (its measurements.csv) without rendering or running the front end; "
                   "the scenario may differ from DIR's only in [estimation] and "
                   "[evaluation]; nothing is written there")
@click.option("--no-report", is_flag=True, help="skip metrics, figures and report.md")
@click.option("--quiet", "-q", is_flag=True,
              help="no progress bars or log lines (warnings still go to stderr)")
@_user_errors
def run(config, mode, duration, seed, sets, out, images_from, measurements_from, no_report,
        quiet):
    """Run a scenario end to end and write a run directory.

    With --images, the estimation of a rendered sequence is run again, or on its first
    seconds (--duration) while the rest is still rendering, without touching it.  With
    --measurements, only the back end and the evaluation run again, on another rendered
    run's measurements: a study of estimator settings on one sequence."""
    scn = _load(config, duration, seed, sets)
    out = out or Path("outputs") / f"{Path(config).stem}_{mode}_seed{scn.run.seed}"
    from pipeline.run import check_run_out, run_scenario
    # (again in run_scenario): one error first
    check_run_out(scn, mode, out, images_from, measurements_from)
    _check_windows(scn, lambda m: _log(f"warning: {m}"))
    if mode == "rendered" and measurements_from is None:    # (nothing renders with it)
        from pipeline.llvm_check import require_llvm
        require_llvm()
    log = (lambda s: None) if quiet else _log
    timing = run_scenario(scn, mode, out, progress=not quiet, report=not no_report,
                          source=str(config), log=log, warn=_log, images_from=images_from,
                          measurements_from=measurements_from)
    if not no_report:                 # what the report warns of (a window said so above)
        _report_warnings(out, windows=False)
    log(f"done in {timing['wall_s'] + timing.get('report_s', 0.0):.1f} s")
    click.echo(str(out / "report.md") if not no_report else str(out))


@main.command()
@config_opt
@duration_opt
@seed_opt
@set_opt
@out_opt
@click.option("--shard", default="1/1", show_default=True, metavar="K/N",
              help="render only the frames k with k mod N = K-1 (1 <= K <= N); N processes "
                   "or machines with --shard 1/N .. N/N and one --out render the sequence "
                   "in parallel, byte for byte as one process would")
@click.option("--start", "start_s", type=click.FloatRange(min=0.0), default=0.0,
              show_default=True, metavar="S",
              help="render only the frames at t >= S [s] (with --duration: a window of the "
                   "run); the frames before are rendered by a later call without --start, "
                   "or by 'satpose run --mode rendered' on the same --out")
@click.option("--threads", type=click.IntRange(min=1), default=None, metavar="T",
              help="drjit (Mitsuba LLVM) threads [default: every core]; keep shards on one "
                   "machine x threads <= cores")
@click.option("--quiet", "-q", is_flag=True, help="no progress bar")
@_user_errors
def render(config, duration, seed, sets, out, shard, start_s, threads, quiet):
    """Render the stereo image sequence with labels (no estimation).

    Resumable: frames whose images exist are skipped.  After sharded renders, running
    this once more without --shard (nothing left to render) writes labels.json for every
    frame; 'satpose run --mode rendered --out DIR' does so too."""
    scn = _load(config, duration, seed, sets)
    out = out or Path("outputs") / f"{Path(config).stem}_render_seed{scn.run.seed}"
    shard_kn = _parse_shard(shard, scn)
    _check_start(start_s, scn)
    from pipeline.llvm_check import require_llvm
    require_llvm()
    if threads is not None:
        import drjit as dr
        dr.set_thread_count(threads)
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
        if threads > cores:
            _log(f"--threads {threads} is more than this machine's {cores} cores: the "
                 f"threads contend and the render slows (keep shards x threads <= cores)")
    from pipeline.render_run import render_sequence
    from pipeline.io import remove_stale_temporaries
    from pipeline.run import (check_render_dir, check_resumable, check_target_in_front,
                              resolve, write_scenario, write_truth)
    from pipeline.truth import simulate_truth
    scn = resolve(scn, "render", str(config))
    check_render_dir(out)
    check_resumable(scn, out)
    truth = simulate_truth(scn)
    check_target_in_front(truth)
    if out.is_dir():
        remove_stale_temporaries(out, (lambda s: None) if quiet else _log)
    out.mkdir(parents=True, exist_ok=True)
    write_scenario(scn, out)
    write_truth(truth, out)
    timing = render_sequence(scn, truth, out, seed=scn.run.seed, progress=not quiet,
                             shard=shard_kn, start_s=start_s)
    if not quiet:
        what = "" if shard_kn == (1, 1) else f" (shard {shard})"
        what += f" from {start_s:g} s" if start_s > 0 else ""
        pair = timing["s_per_stereo_pair"]
        _log(f"rendered {timing['frames_rendered']} stereo pairs{what} in "
             f"{timing['wall_s']:.1f} s" + (f" ({pair:.2f} s a pair)" if pair else "")
             + f", {timing['frames_on_disk']} of {timing['frames_total']} on disk "
             f"({timing['resolution_px'][0]}×{timing['resolution_px'][1]} px, "
             f"{timing['spp']} spp)")
    click.echo(str(out))


def _parse_shard(text: str, scn: Scenario) -> tuple[int, int]:
    """--shard K/N -> (K, N); InputError naming the option and the fix."""
    from pipeline.render_run import check_shard
    k, sep, n = text.partition("/")
    try:
        kn = (int(k), int(n))
    except ValueError:
        kn = None
    if not sep or kn is None:
        raise InputError(f"--shard {text!r}: expected K/N with 1 <= K <= N, e.g. --shard 1/4")
    try:
        check_shard(kn, scn)
    except ValueError as exc:
        raise InputError(f"--{exc}") from None
    return kn


def _check_start(start_s: float, scn: Scenario) -> None:
    """--start S: InputError naming the option and the fix."""
    from pipeline.render_run import check_start
    try:
        check_start(start_s, scn)
    except ValueError as exc:
        raise InputError(f"--{exc}") from None


@main.command()
@click.argument("run_dir", type=_Path(path_type=Path, file_okay=False))
@click.option("--compare-to", type=_Path(path_type=Path, file_okay=False), default=None,
              help="a sibling run (e.g. synthetic) to set beside this one")
@_user_errors
def report(run_dir, compare_to):
    """(Re)build metrics.json, figures and report.md from a run's files."""
    if compare_to is not None and compare_to.resolve() == run_dir.resolve():
        raise InputError(f"--compare-to {compare_to}: that is the run itself; give a sibling "
                         f"run of the same scenario (e.g. its synthetic twin)")
    for d in [run_dir] + ([compare_to] if compare_to else []):
        if not d.is_dir():
            raise InputError(f"{d}: no such directory; give a run directory (what "
                             f"'satpose run' printed)")
        for name in ("scenario.toml", "truth.csv", "estimates.csv"):
            if not (d / name).is_file():
                started, src = _started(d)
                if started in ("synthetic", "rendered") and (src or not (d / "images").is_dir()):
                    # a run began here and did not finish (with images of its own: as a
                    # render, below; a run on another's measurements links that run's)
                    more = f" --measurements {src}" if src else ""
                    raise InputError(
                        f"{d}: missing {name}: the run there did not finish (interrupted, "
                        f"or it failed); 'satpose run --mode {started} --config "
                        f"{d / 'scenario.toml'}{more} --out {d}' runs it again")
                fix = (f"it holds a render: 'satpose run --mode rendered --config "
                       f"{d / 'scenario.toml'} --out {d}' estimates from its images"
                       if (d / "images").is_dir() and (d / "scenario.toml").is_file()
                       else f"create one with 'satpose run --out {d}'")
                raise InputError(f"{d}: missing {name} — is this a satpose run directory? "
                                 f"({fix})")
    load_scenario(run_dir / "scenario.toml")
    from pipeline.report import build_report
    path = build_report(run_dir, compare_to=compare_to)  # (the sibling is only read)
    _report_warnings(run_dir)
    click.echo(str(path))


def _started(run_dir: Path) -> tuple[str | None, str]:
    """The mode [meta] of run_dir/scenario.toml records ("synthetic", "rendered", "render"
    for a render alone; None where it is missing or does not read) and the run whose
    measurements it took (``measurements_from``, "" for none)."""
    try:
        meta = load_scenario(run_dir / "scenario.toml").meta
    except (ScenarioError, OSError):
        return None, ""
    return getattr(meta, "mode", None), getattr(meta, "measurements_from", "") or ""


def _report_warnings(run_dir: Path, windows: bool = True) -> None:
    """Say on stderr what the report of run_dir warns of (metrics.json's warnings, and a
    filter that stopped: report.md says so at its top), with or without ``windows``, the
    warnings of evaluation windows the run did not reach (``run`` said those before)."""
    from pipeline.evaluate import WINDOW_NOT_REACHED
    from pipeline.io import read_json
    m = read_json(run_dir / "metrics.json")
    for name, f in sorted((m.get("filter_failures") or {}).items()):
        _log(f"warning: the {name.upper()} stopped at t = {f['t']:g} s ({f['error']}); its "
             f"estimates end there")
    for w in m.get("warnings", []):
        if windows or WINDOW_NOT_REACHED not in w:
            _log(f"warning: {w}")


@main.command()
@config_opt
@click.option("--resolution", type=click.IntRange(min=16), default=512, show_default=True,
              help="render width and height [px] for the render stage")
@click.option("--spp", type=click.IntRange(min=1), default=16, show_default=True,
              help="samples per pixel of the timed render")
@click.option("--out", type=_Path(path_type=Path, dir_okay=False), default=None,
              metavar="FILE", help="also write the figures as JSON")
@_user_errors
def bench(config, resolution, spp, out):
    """Performance table: synthetic run, render pair (compile vs cached), front end,
    the render with the other pixel sampler, a map adjustment at a loop closure (diagonal
    against partial pivoting), the KF re-filter (batched against one by one), peak memory."""
    from pipeline.bench import run_bench
    from pipeline.llvm_check import require_llvm
    if out is not None and out.parent.is_dir() and not os.access(out.parent, os.W_OK):
        raise InputError(f"--out {out}: {out.parent} is not writable; choose another --out")
    if out is not None and not out.parent.is_dir():       # before minutes of measuring
        raise InputError(f"--out {out}: {out.parent} is not a directory; create it or "
                         f"choose another FILE")
    scn = _load(config, None, None)       # [frontend] checked, the file named
    require_llvm()
    run_bench(scn, resolution=resolution, spp=spp, out=out, echo=click.echo, log=_log)


@main.command()
@config_opt
@click.option("--seeds", "n_seeds", type=click.IntRange(min=1), default=20, show_default=True,
              help="number of seeded runs")
@click.option("--first-seed", type=click.IntRange(min=0), default=None,
              help="default: the scenario's run.seed")
@click.option("--initial", "initial", type=click.Choice(["drawn", "paper"]), default=None,
              help="initial estimates: 'drawn' per seed from each filter's P0 around the truth "
                   "(the textbook NEES test), or the paper's fixed initial errors "
                   "(sets montecarlo.initial_estimate; default: 'drawn', or the value a "
                   "--set of that key gives; the scenario file's value is not used)")
@duration_opt
@set_opt
@click.option("--out", type=_Path(path_type=Path, file_okay=False), default=None,
              metavar="DIR", help="Monte Carlo directory: a run directory per seed under it "
                                  "(default outputs/<config name>_montecarlo)")
@click.option("--quiet", "-q", is_flag=True,
              help="no progress bar or NEES lines (warnings still go to stderr)")
@_user_errors
def montecarlo(config, n_seeds, first_seed, initial, duration, sets, out, quiet):
    """Synthetic Monte Carlo: average NEES/NIS of KF, EKF, UKF against 95 % χ² bands.

    Each seed draws new measurement noise; with --initial drawn (default) also a new
    initial estimation error e ~ N(0, P0) of every filter (the inertia ratios conditioned
    on a rigid body).  Resumable: seeds whose run directory is complete are not run again.
    Exit code 1 when a seed failed (the others are still averaged)."""
    from pipeline.montecarlo import check_montecarlo_dir, monte_carlo
    from pipeline.run import frontend_ignored, run_scenario
    from pipeline.progress import progress_bar
    # the option, else a --set of the key, else the textbook test ("drawn")
    given = flatten_overrides(_parse_sets(sets))
    if "run.seed" in given:
        raise InputError(f"--set run.seed={given['run.seed']!r}: a Monte Carlo runs the seeds "
                         f"--first-seed … --first-seed + --seeds - 1; give --first-seed instead")
    key = "montecarlo.initial_estimate"
    if initial is not None and key in given and given[key] != initial:
        raise InputError(f"--initial {initial} and --set {key}={given[key]!r} disagree: "
                         f"give one of them")
    if initial is None and key not in given:
        initial = "drawn"
    initial_set = () if initial is None else (f"montecarlo.initial_estimate={initial}",)
    scn = _load(config, duration, None, sets + initial_set)
    out = out or Path("outputs") / f"{Path(config).stem}_montecarlo"
    check_montecarlo_dir(out)             # (again in monte_carlo): before the progress bar
    _check_windows(scn, lambda m: _log(f"warning: {m}"), inertia=False)
    if scn.frontend:                      # once here: its seeds' runs are quiet
        _log(frontend_ignored(scn))
    bar = progress_bar(total=n_seeds, desc="monte carlo", unit="run", disable=quiet)
    log = (lambda s: None) if quiet else _log

    def run_fn(s, run_dir):
        run_scenario(s, "synthetic", run_dir, progress=False, report=False, source=str(config))

    def done(_seed):                       # called for every seed, run or resumed
        bar.update(1)

    try:
        res = monte_carlo(scn, n_seeds, out, run_fn, first_seed=first_seed, on_seed=done,
                          log=log)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    except RuntimeError as exc:                     # every seed failed: nothing to average
        click.echo(f"satpose: {exc}", err=True)
        sys.exit(1)
    finally:
        bar.close()
    for name, f in res["filters"].items():
        ne = f["nees"]
        if ne["average"] is None:
            log(f"{name}: no estimates inside its evaluation window (is --duration too short?)")
            continue
        log(f"{name}: average NEES {ne['average']:.2f}, 95 % band [{ne['band'][0]:.2f}, "
            f"{ne['band'][1]:.2f}]: {'consistent' if ne['inside'] else 'NOT consistent'}")
    click.echo(str(out / "consistency.md"))
    if res["failed_runs"]:
        f = res["failed_runs"]
        click.echo(f"satpose: {len(f)} of {res['n_requested']} runs failed and are left out "
                   f"(first, seed {f[0]['seed']}: {f[0]['error']}); see "
                   f"{out / 'consistency.md'}", err=True)
        sys.exit(1)


@main.command()
@click.argument("sweep", type=_Path(path_type=Path, dir_okay=False))
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="cases run at once (worker processes); rendered cases get "
                   "cores // workers drjit threads each")
@click.option("--out", type=_Path(path_type=Path, file_okay=False), default=None,
              metavar="DIR", help="batch directory (default outputs/<sweep name>)")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="a dask.distributed scheduler (e.g. tcp://host:8786) whose workers run "
                   "the cases instead of --workers; every worker must see --out at its "
                   "absolute path (needs the 'dist' extra)")
@click.option("--quiet", "-q", is_flag=True, help="no progress bar")
@_user_errors
def batch(sweep, workers, out, scheduler, quiet):
    """Run every case of a SWEEP file (TOML: base scenario, [set], [grid], [[case]]).

    Each case writes a run directory under DIR; DIR/summary.csv and summary.md hold every
    case's status and headline metrics (updated as cases finish).  Resumable: finished
    cases are not run again.  Exit code 1 when a case failed (the others still run).
    See pipeline/batch.py for the file format."""
    from pipeline.batch import SchedulerError, check_batch_dir, load_sweep, run_batch
    if scheduler is not None and workers > 1:
        raise InputError(f"--workers {workers} and --scheduler {scheduler}: the scheduler's "
                         f"workers run the cases; give one of them")
    from pipeline.progress import progress_bar
    sw = load_sweep(sweep)
    out = out or Path("outputs") / sweep.stem
    check_batch_dir(sw, out)              # (again in run_batch): before the progress bar
    late: dict[str, list[str]] = {}        # what _check_windows says -> the cases it concerns
    for c in sw.cases:
        _check_windows(c.scenario, lambda m, n=c.name: late.setdefault(m, []).append(n))
    for msg, names in late.items():
        who = ("every case" if len(names) == len(sw.cases) else
               "case" + "s" * (len(names) > 1) + " " + ", ".join(names[:5])
               + (f" and {len(names) - 5} more" if len(names) > 5 else ""))
        _log(f"warning: {who}: {msg}")
    if sw.mode == "rendered" and sw.measurements is None:    # (nothing renders with it)
        from pipeline.llvm_check import require_llvm
        require_llvm()
    if sw.measurements is not None and sw.cases:   # (their [frontend] is the measurements')
        from pipeline.run import front_end_difference
        other = front_end_difference(sw.measurements / "front_end.json", sw.cases[0].scenario,
                                     sw.measurements)
        if other is not None:
            _log(f"every case: {other}")
    if scheduler is not None and not quiet:
        from pipeline.batch import SCHEDULER_TIMEOUT_S
        _log(f"connecting to the dask scheduler at {scheduler} (waiting up to "
             f"{SCHEDULER_TIMEOUT_S:g} s)")
    bar = progress_bar(total=len(sw.cases), desc="batch", unit="case", disable=quiet)

    def on_case(name, st):
        bar.update(1)
        if st["status"] == "failed":
            bar.write(f"satpose: case {name} failed: {st['error']}", file=sys.stderr)

    try:
        rows = run_batch(sw, out, workers=workers, on_case=on_case, scheduler=scheduler,
                         log=_log)
    except SchedulerError as exc:
        raise InputError(str(exc)) from None
    finally:
        bar.close()
    failed = [r["case"] for r in rows if r["status"] == "failed"]
    click.echo(str(out / "summary.md"))
    if failed:
        _log(f"{len(failed)} of {len(rows)} cases failed: {', '.join(failed)} "
             f"(errors in {out / 'summary.md'}; rerun the same command to retry them)")
        sys.exit(1)


if __name__ == "__main__":
    main()
