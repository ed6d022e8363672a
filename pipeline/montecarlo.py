"""Monte Carlo consistency of the filters: average NEES and NIS over N seeded runs.

For N runs and a statistic of d degrees of freedom, the run-average at each time step,
ε̄_k = (1/N) Σ_i ε_k^i, is χ²(N d)/N distributed when the filter is consistent, so its
95 % two-sided band is ``chi2.ppf([0.025, 0.975], N d) / N`` (Bar-Shalom, Li & Kirubarajan,
"Estimation with Applications to Tracking and Navigation", §5.4.2).  We report, per filter,
the fraction of time steps whose ε̄_k lies in that band (≈ 0.95 when consistent) and the
window mean of ε̄_k against the same band ("inside").

Initial estimates (``montecarlo.initial_estimate``, ``satpose montecarlo --initial``):
"drawn" draws each filter's initial error per seed from its own P0 around the truth
(pipeline.estimation.drawn_initial_state) — the textbook test, where ε̄_k is χ²(Nd)/N from
the first step; "paper" keeps the paper's fixed initial errors in every seed, so only the
measurement noise varies and the band is a test of the steady state only.

Windows are the scenario's: the KF from ``evaluation.convergence_s``, the EKF/UKF over
``evaluation.rotation_window_s``.  They do not enter the runs, so a Monte Carlo resumed
with other windows scores the finished seeds again instead of refusing them.

Where an excess sits: the same test on each block of the state (``BLOCKS``: the block's
error against its own diagonal block of P) and every run's window-mean NEES (``per_run``) —
a few runs far above the rest (a hard start) read differently from every run a little high
(a missing noise term), and consistent blocks with an inconsistent whole point at the
cross-covariances.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Callable

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.evaluate import FILTERS, chi2_band, nees, run_series, window_mask  # noqa: E402
from pipeline.io import (RunFileError, atomic_path, error_text,  # noqa: E402
                         remove_stale_temporaries,
                         write_json, write_text)
from pipeline.run import check_group_dir, check_same_scenario  # noqa: E402
from pipeline.signals import stopped_by_signal  # noqa: E402
from scenes.config import Scenario  # noqa: E402

RunFn = Callable[[Scenario, Path], object]
NIS_DOF = 3
OUTPUTS = ("consistency.json", "consistency.png", "consistency.md")
SEED_DIR = re.compile(r"seed_\d{6,}")             # f"seed_{seed:06d}"
# (name, first, last + 1) of each filter's error state: KF [ρ, ρ̇, b]; EKF/UKF [δθ, δω, δI]
BLOCKS = {"kf": (("position", 0, 3), ("velocity", 3, 6), ("mass_centre", 6, 9)),
          "rot": (("attitude", 0, 3), ("rate", 3, 6), ("inertia", 6, 11))}


def _blocks(name: str):
    """The ``BLOCKS`` of filter ``name`` ("kf", or a rotational filter)."""
    return BLOCKS["kf" if name == "kf" else "rot"]


def _error_states(run, s) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{filter: (error (K, d), covariance (K, d, d))} of one run, in the filters' error
    states (pipeline.evaluate.error_series); filters without a covariance are left out."""
    cov = run.cov or {}
    n = len(s.t)
    out = {}
    if "P_kf" in cov and len(cov["P_kf"]) == n:
        out["kf"] = (s.kf_err_state, np.asarray(cov["P_kf"]))
    for f in FILTERS:
        if f"P_{f}" in cov and len(cov[f"P_{f}"]) == n:
            out[f] = (s.rot[f]["err_state"], np.asarray(cov[f"P_{f}"]))
    return out


def _block_nees(e: np.ndarray, P: np.ndarray, blocks) -> dict[str, np.ndarray]:
    """{block: (K,) NEES of that block against its diagonal block of P}."""
    return {name: nees(e[:, a:b], P[:, a:b, a:b]) for name, a, b in blocks}


def _stats(values: np.ndarray, window: np.ndarray, dof: int) -> dict:
    """Consistency block of an (N_runs, K) array of per-step NEES or NIS values.

    A run without a value at a step (a filter that stopped: NaN) is left out of that step's
    average, and the step's band is that of the runs that have one; the window average is
    tested against the band of the fewest runs that contribute in the window
    (``n_runs_min``: the wider band)."""
    n_k = np.sum(np.isfinite(values), axis=0)            # runs with a value, per step
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # steps where no run has a value
        avg = np.nanmean(values, axis=0)                 # ε̄_k over those runs
    w = window & (n_k > 0)
    n_min = int(n_k[w].min()) if w.any() else values.shape[0]
    lo, hi = chi2_band(dof, max(n_min, 1))
    band_k = np.full((2, len(n_k)), np.nan)              # each step's band, its own N
    for n in np.unique(n_k[n_k > 0]):
        band_k[:, n_k == n] = np.array(chi2_band(dof, int(n)))[:, None]
    inside = (avg >= band_k[0]) & (avg <= band_k[1])
    mean = float(np.mean(avg[w])) if w.any() else None
    return {"dof": dof, "band": [lo, hi], "average": mean, "n_runs_min": n_min,
            "inside": bool(mean is not None and lo <= mean <= hi),
            "frac_steps_inside_band": float(np.mean(inside[w])) if w.any() else None,
            "n_steps": int(w.sum()), "per_step": avg.tolist()}


def check_montecarlo_dir(out_dir: Path) -> None:
    """ScenarioError unless ``out_dir`` is new, empty or an earlier Monte Carlo's
    (:func:`pipeline.run.check_group_dir`: its outputs and seed directories)."""
    check_group_dir(out_dir, "Monte Carlo",
                    lambda p: p.name in OUTPUTS or (p.is_dir() and SEED_DIR.fullmatch(p.name)))


def monte_carlo(scn: Scenario, n_seeds: int, out_dir: str | Path, run_fn: RunFn,
                first_seed: int | None = None, resume: bool = True,
                on_seed: Callable[[int], None] | None = None,
                log: Callable[[str], None] = lambda s: None) -> dict:
    """Run ``n_seeds`` seeds of ``scn`` through ``run_fn`` and test NEES/NIS consistency.

    run_fn(scn_with_seed, run_dir) must leave truth.csv, estimates.csv, covariances.npz,
    feature_map.json and scenario.toml in run_dir.  Seeds are first_seed … first_seed+N−1
    (default: the scenario's seed onward); with ``resume`` a seed whose run directory already
    holds all of those files is not run again, unless one of them does not read (cut short
    or edited: RunFileError), when it runs again.  ``out_dir`` must be new, empty or an
    earlier Monte Carlo's (:func:`pipeline.run.check_group_dir`).  A run_fn that raises (e.g. a
    filter whose covariance stops being positive definite) is listed in ``failed_runs``
    and left out of the averages; N is the number of runs that finished (per step, of those
    with a value there: a filter that stopped leaves NaN, :func:`_stats`).
    Writes ``out_dir/consistency.json``, ``consistency.png`` and ``consistency.md``; returns
    the dict.  Example run_fn: ``lambda s, d: run_scenario(s, "synthetic", d, report=False)``.
    ``log`` gets one line when temporaries of a killed run are removed from ``out_dir``.
    """
    if n_seeds < 1:
        raise ValueError(f"n_seeds must be >= 1, got {n_seeds}")
    out_dir = Path(out_dir)
    check_montecarlo_dir(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)     # a path that cannot be one: said now
    remove_stale_temporaries(out_dir, log)      # all seeds': a done one is not run again
    seed0 = scn.run.seed if first_seed is None else first_seed
    names = ["kf", *FILTERS]
    nees_all = {f: [] for f in names}
    nis = {f: [] for f in names}
    blocks = {f: {b[0]: [] for b in _blocks(f)} for f in names}
    t = None
    run_dirs, seeds, failed, kept = [], [], [], 0
    for seed in range(seed0, seed0 + n_seeds):
        run_dir = out_dir / f"seed_{seed:06d}"
        done = all((run_dir / n).exists() for n in ("scenario.toml", "truth.csv", "estimates.csv",
                                                    "covariances.npz", "feature_map.json"))
        seed_scn = scn.with_overrides(**{"run.seed": seed})
        loaded = None
        if resume and done:
            # the windows (evaluation.*) are this call's, not the run's: a seed whose run
            # differs only there is scored again, not refused
            check_same_scenario(run_dir, seed_scn, "a run",
                                f"the same command runs seed {seed} again",
                                ignore=("meta", "evaluation"), error=ValueError)
            try:
                loaded = run_series(run_dir)
            except RunFileError:           # a file cut short or edited: run the seed again
                pass
        if loaded is None:
            try:
                run_fn(seed_scn, run_dir)
            except OSError:                # the disk's or the path's, not the seed's
                raise
            except Exception as exc:       # a diverged filter is a result, not a crash
                if stopped_by_signal(exc):     # Ctrl-C inside mi.render: drjit's error
                    raise
                failed.append({"seed": seed, "error": error_text(exc)})
                if on_seed is not None:
                    on_seed(seed)
                continue
            loaded = run_series(run_dir)
        else:
            kept += 1
        if on_seed is not None:
            on_seed(seed)
        run, s, _ = loaded
        if t is None:
            t = s.t
        elif len(s.t) != len(t) or np.max(np.abs(s.t - t)) > 1e-6:
            raise ValueError(f"{run_dir}: its frame times differ from the first run's")
        nees_all["kf"].append(s.kf_nees)
        nis["kf"].append(np.asarray(s.kf_nis, float))
        for f in FILTERS:
            nees_all[f].append(s.rot[f]["nees"])
            nis[f].append(np.asarray(s.rot[f]["nis"], float))
        states = _error_states(run, s)
        for f in names:
            k = len(s.t)
            per = (_block_nees(*states[f], _blocks(f))
                   if f in states else {})
            for b in blocks[f]:
                blocks[f][b].append(per.get(b, np.full(k, np.nan)))
        run_dirs.append(run_dir.name)
        seeds.append(seed)
    if kept:
        log(f"{kept} of {n_seeds} seed{'s' * (n_seeds != 1)}' runs were already in {out_dir} "
            f"and are kept, not run again")
    mine = {f"seed_{seed:06d}" for seed in range(seed0, seed0 + n_seeds)}
    others = sorted(p.name for p in out_dir.glob("seed_*") if p.is_dir() and p.name not in mine)
    if others:
        log(f"{out_dir} also holds {', '.join(others[:3])}"
            f"{f' and {len(others) - 3} more' if len(others) > 3 else ''}, not among this "
            f"call's seeds {seed0}–{seed0 + n_seeds - 1}: left out of its average")
    if not seeds:
        raise RuntimeError(f"monte_carlo: all {n_seeds} runs failed; first: {failed[0]['error']}")
    ev = scn.evaluation
    kf_win = window_mask(ev.convergence_s, np.inf, t)
    rot_win = window_mask(*ev.rotation_window_s, t)
    result = {"n_runs": len(seeds), "n_requested": n_seeds, "seeds": seeds,
              "failed_runs": failed,
              "measurement_noise": scn.estimation.measurement_noise,
              "initial_estimate": scn.montecarlo.initial_estimate,
              "level": 0.95, "t": t.tolist(), "runs": run_dirs, "filters": {}}
    for name, dof, win in [("kf", 9, kf_win)] + [(f, 11, rot_win) for f in FILTERS]:
        spec = _blocks(name)
        result["filters"][name] = {
            "nees": _stats(np.array(nees_all[name]), win, dof),
            "nis": _stats(np.array(nis[name]), win, NIS_DOF),
            "blocks": {b: _stats(np.array(blocks[name][b]), win, hi - lo)
                       for b, lo, hi in spec},
            "window_s": [float(t[win][0]), float(t[win][-1])] if win.any() else None}
        for b in result["filters"][name]["blocks"].values():
            del b["per_step"]                            # the figure shows the whole state
    result["per_run"] = [
        {"seed": seed, "run": rd, **{
            name: _nanmean_window(nees_all[name][i], kf_win if name == "kf" else rot_win)
            for name in names}}
        for i, (seed, rd) in enumerate(zip(seeds, run_dirs))]
    write_json(out_dir / "consistency.json", result)
    consistency_figure(result, out_dir / "consistency.png")
    from pipeline.report import consistency_section
    write_text(out_dir / "consistency.md", consistency_section(result)
               + "\n![ANEES and ANIS](consistency.png)\n")
    return result


def _nanmean_window(values: np.ndarray, window: np.ndarray) -> float | None:
    """One run's mean NEES over the window (None when no finite value)."""
    v = np.asarray(values, float)[window]
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else None


def consistency_figure(result: dict, path: Path) -> Path:
    """ANEES and ANIS of each filter against their N-run 95 % χ² bands, with the window
    each is averaged over shaded (``window_s``) and its mean drawn across it."""
    from pipeline.plots import WINDOW_SHADE, plain_log_ticks, plain_number
    t = np.asarray(result["t"])
    names = list(result["filters"])
    with plt.rc_context({"font.size": 9, "axes.grid": True, "grid.alpha": 0.3,
                         "axes.titlesize": 8, "legend.fontsize": 8}):
        fig, axes = plt.subplots(len(names), 2, figsize=(10, 2.3 * len(names) + 0.6),
                                 sharex=True, squeeze=False)
        for i, name in enumerate(names):
            window = result["filters"][name].get("window_s")
            for j, q in enumerate(("nees", "nis")):
                b = result["filters"][name][q]
                ax = axes[i, j]
                ax.semilogy(t, b["per_step"], lw=0.7, color="C0", label="average over the runs")
                ax.axhspan(*b["band"], color="g", alpha=0.15,
                           label=f"95 % band, N = {result['n_runs']}")
                ax.axhline(b["dof"], color="k", lw=0.6, label="dof")
                if window is not None:
                    ax.axvspan(*window, **WINDOW_SHADE, zorder=0, label="averaged window")
                    if b.get("average") is not None:
                        ax.hlines(b["average"], *window, color="C3", ls="--", lw=1.0,
                                  label="window mean")
                    where = f"window {window[0]:g}–{window[1]:g} s"
                    if b.get("average") is not None:
                        lo, hi = (plain_number(v) for v in b["band"])
                        where += f": mean {plain_number(b['average'])}, band {lo}–{hi}"
                else:
                    where = "no steps in its evaluation window"
                ax.set_title(f"{name.upper()} A{q.upper()} ({b['dof']} dof), {where}",
                             loc="left")
                plain_log_ticks(ax)
                ax.set_ylabel(f"{name.upper()} A{q.upper()} [-]")
        for ax in axes[-1]:
            ax.set_xlabel("time [s]")
        seen = {}
        for ax in axes.ravel():                     # every entry once, whichever panel has it
            for h, lab in zip(*ax.get_legend_handles_labels()):
                seen.setdefault(lab, h)
        fig.legend(list(seen.values()), list(seen), loc="upper center", ncol=len(seen),
                   bbox_to_anchor=(0.5, 0.96), frameon=False)
        n = result["n_runs"]
        fig.suptitle(f"Monte Carlo consistency, {n} run{'s' * (n != 1)} "
                     f"(noise: {result['measurement_noise']}, initial estimates: "
                     f"{result.get('initial_estimate', 'paper')})", y=0.995)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=150, bbox_inches="tight")
        plt.close(fig)
    return path
