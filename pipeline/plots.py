"""Figures equivalent to the paper's Figures 3-11, plus NEES and detections, as PNG.

Every figure is drawn from :class:`pipeline.evaluate.Series` (errors against the truth in
the filters' frames) with the filters' own ±3σ bounds.  Figures 5-9 show the whole run on
the left and the evaluation window on the right, so that both the initial transient and
the steady-state accuracy the paper quotes can be read.  matplotlib's Agg backend, 150 dpi.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.evaluate import (FILTERS, RATIO_NAMES, RunData, Series, chi2_band,  # noqa: E402
                               run_series)
from pipeline.estimation import attitude_and_noise  # noqa: E402
from pipeline.io import atomic_path  # noqa: E402

DPI = 150
AXIS_COLORS = ("#1f77b4", "#d62728", "#2ca02c")
FILTER_COLORS = {"ekf": "#ff7f0e", "ukf": "#1f77b4"}
STYLE = {"font.size": 9, "axes.grid": True, "grid.alpha": 0.3, "axes.titlesize": 10,
         "legend.fontsize": 8, "lines.linewidth": 1.0, "figure.dpi": DPI,
         "savefig.dpi": DPI, "savefig.bbox": "tight"}
FIGURES = ("fig03_triad_attitude_error.png", "fig04_quest_attitude_error.png",
           "fig05_position_error.png", "fig06_velocity_error.png", "fig07_mass_centre.png",
           "fig08_attitude_error_ekf_ukf.png", "fig09_rate_error_ekf_ukf.png",
           "fig10_inertia_ratios_ekf.png", "fig11_inertia_ratios_ukf.png", "nees.png")
RIGID_FIGURE = "rigid_attitude_error.png"     # where the filters take the rigid fit (rendered mode)


@contextmanager
def _style():
    with plt.rc_context(STYLE):
        yield


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def _note(ax, text: str) -> None:
    """A small grey note in an axis's lower left (what runs off its scale)."""
    ax.text(0.01, 0.03, text, transform=ax.transAxes, va="bottom", fontsize=7, color="0.3",
            bbox=dict(fc="white", ec="none", alpha=0.8, pad=1))


def _off_scale(ax, peak: float, unit: str) -> None:
    amount = f"{peak:.0f}" if peak >= 100 else f"{peak:.3g}"
    _note(ax, f"±3σ off-scale, up to {amount} {unit}")


def _panels_legend_and_title(fig, axes, title: str) -> None:
    """One legend (the first panel's entries) above a 3 × 2 grid, time on the bottom row."""
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=len(labels),
               bbox_to_anchor=(0.5, 0.955), frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title, y=0.995)


def _error_limits(errs: list[np.ndarray], sigs: list[np.ndarray], mask: np.ndarray,
                  spread: float = 3.0) -> tuple[float, bool]:
    """(half height, clipped) of an error axis over the samples ``mask``. The axis holds the
    errors and the ±3σ bounds, unless a bound peaks more than ``spread`` times above the
    errors and the bound's median (a consider term where few points are in view, the
    start's P0): scaled to such a peak the axis would flatten the errors it is there to
    show, so it is then cut at the errors or the bound's median, whichever is larger."""
    def finite(parts):
        v = np.concatenate([np.abs(p[mask]).ravel() for p in parts]) if parts else np.zeros(0)
        return v[np.isfinite(v)]
    err, bound = finite(errs), 3 * finite(sigs)
    e = err.max() if len(err) else 0.0
    if len(bound) == 0:
        return (1.15 * e if e > 0 else 1.0), False
    base = max(e, float(np.median(bound)))
    if base == 0.0 or bound.max() <= spread * base:
        top = max(e, bound.max())
        return (1.15 * top if top > 0 else 1.0), False
    return 1.15 * base, True


def _error_figure(path: Path, t: np.ndarray, curves: list[tuple[str, np.ndarray, np.ndarray | None, str]],
                  unit: str, quantity: str, title: str, window: tuple[float, float]) -> Path:
    """3 rows (x, y, z) × 2 columns (whole run, window) of errors with dashed ±3σ bounds.

    curves: (label, err (N, 3), sig (N, 3) or None, colour), already in display units.
    An axis whose bound peaks far above its errors is cut (:func:`_error_limits`) and says
    how far the bound goes.
    """
    spans = (np.ones(len(t), bool), (t >= window[0]) & (t <= window[1]))
    with _style():
        fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex="col")
        for i, a in enumerate("xyz"):
            for col, span in enumerate(spans):
                ax = axes[i, col]
                for label, err, sig, color in curves:
                    ax.plot(t, err[:, i], color=color, label=f"{label} error")
                    if sig is not None:
                        ax.plot(t, 3 * sig[:, i], color=color, ls="--", lw=0.7,
                                label=f"{label} ±3σ")
                        ax.plot(t, -3 * sig[:, i], color=color, ls="--", lw=0.7)
                ax.set_ylabel(f"{quantity} {a} [{unit}]")
                if col == 1:
                    ax.set_xlim(*window)
                sigs = [c[2][:, i] for c in curves if c[2] is not None]
                top, clipped = _error_limits([c[1][:, i] for c in curves], sigs, span)
                if col == 1 or clipped:       # the whole run otherwise scales itself
                    ax.set_ylim(-top, top)
                if clipped:
                    peak = max(np.nanmax(3 * sg[span]) for sg in sigs
                               if np.isfinite(sg[span]).any())
                    _off_scale(ax, peak, unit)
        axes[0, 0].set_title("whole run")
        axes[0, 1].set_title(f"window {window[0]:g}-{window[1]:g} s")
        _panels_legend_and_title(fig, axes, title)
        return _save(fig, path)


def _robust_sigma(e: np.ndarray) -> float:
    """1.4826 × the median absolute deviation: σ of a Gaussian, untouched by a few outliers."""
    return float(1.4826 * np.median(np.abs(e - np.median(e))))


def _determination_limits(e: np.ndarray) -> tuple[float, float, int] | None:
    """(low, high, frames outside) of a single-frame error axis whose outlier frames — more
    than 9 sample σ from the median — would set its scale; None where there are none. The
    axis is then the median ± 1.15 × max(3 sample σ, 6 robust σ)."""
    sd = e.std(ddof=1)
    mid = np.median(e)
    robust = _robust_sigma(e)
    if sd == 0.0 or np.abs(e - mid).max() <= 9 * sd:
        return None
    half = 1.15 * max(3 * sd, 6 * robust)
    return mid - half, mid + half, int(np.sum(np.abs(e - mid) > half))


def _attitude_determination(path: Path, s: Series, name: str, fig_no: int | None) -> Path:
    """Single-frame attitude errors with ±3 sample σ; the robust σ (1.4826 × the median
    absolute deviation) beside it, since a few frames with few points can set the sample σ.
    Where such frames lie far out the axis is cut and says how many
    (:func:`_determination_limits`)."""
    err = np.rad2deg(getattr(s, f"{name}_err"))
    ok = np.all(np.isfinite(err), axis=1)
    with _style():
        fig, axes = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
        for i, a in enumerate("xyz"):
            ax = axes[i]
            ax.plot(s.t, err[:, i], color=AXIS_COLORS[i], lw=0.7)
            if ok.sum() > 1:
                e = err[ok, i]
                sd = e.std(ddof=1)
                robust = _robust_sigma(e)
                ax.axhline(3 * sd, color="k", ls=":", lw=0.7)
                ax.axhline(-3 * sd, color="k", ls=":", lw=0.7)
                ax.text(0.01, 0.9, f"σ = {sd:.3f}°, robust σ = {robust:.3f}°",
                        transform=ax.transAxes, va="top")
                cut = _determination_limits(e)
                if cut is not None and cut[2]:
                    ax.set_ylim(cut[0], cut[1])
                    worst = e[np.argmax(np.abs(e - np.median(e)))]
                    _note(ax, f"{cut[2]} frame(s) off-scale, the farthest at {worst:.3g}°")
            ax.set_ylabel(f"δθ {a} [deg]")
        axes[-1].set_xlabel("time [s]")
        label = "rigid fit of the mapped points" if name == "rigid" else name.upper()
        prefix = f"Fig. {fig_no}: " if fig_no is not None else ""
        fig.suptitle(f"{prefix}attitude determination error, {label} "
                     "(q_tgt_from_eci, tgt axes; dotted ±3 sample σ)")
        return _save(fig, path)


def _mass_centre(path: Path, s: Series, window: tuple[float, float]) -> Path:
    """b against the truth over the run (left) and its error over ``window`` (right, the
    steady state's window: millimetres are read there)."""
    b = 1e3 * s.b_est
    sig = 1e3 * s.b_sig
    win = (s.t >= window[0]) & (s.t <= window[1])
    with _style():
        fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex="col")
        for i, a in enumerate("xyz"):
            ax, ax_e = axes[i]
            c = AXIS_COLORS[i]
            ax.plot(s.t, b[:, i], color=c, label="estimate")
            ax.plot(s.t, b[:, i] + 3 * sig[:, i], color=c, ls="--", lw=0.7, label="±3σ")
            ax.plot(s.t, b[:, i] - 3 * sig[:, i], color=c, ls="--", lw=0.7)
            ax.set_ylabel(f"b {a} [mm]")
            bt = 1e3 * s.truth.b_tgt[i]
            if not np.isfinite(bt):
                ax_e.set_visible(False)
                continue
            ax.axhline(bt, color="k", lw=0.8, label="true")
            fin = b[np.isfinite(b[:, i]), i]
            lo = min(bt - 60, fin.min() if len(fin) else bt) - 5
            hi = max(bt + 60, fin.max() if len(fin) else bt) + 5
            ax.set_ylim(lo, hi)
            err = b[:, i] - bt
            ax_e.plot(s.t, err, color=c)
            ax_e.plot(s.t, 3 * sig[:, i], color=c, ls="--", lw=0.7)
            ax_e.plot(s.t, -3 * sig[:, i], color=c, ls="--", lw=0.7)
            ax_e.axhline(0.0, color="k", lw=0.6)
            ax_e.set_xlim(*window)
            if win.any():
                top, clipped = _error_limits([err], [sig[:, i]], win)
                ax_e.set_ylim(-top, top)
                if clipped:
                    _off_scale(ax_e, np.nanmax(3 * sig[win, i]), "mm")
            ax_e.set_ylabel(f"error {a} [mm]")
        axes[0, 0].set_title("estimate, whole run")
        axes[0, 1].set_title(f"estimate − truth, {window[0]:g}-{window[1]:g} s")
        _panels_legend_and_title(fig, axes, "Fig. 7: mass-centre offset b = o_t→o_r (tgt axes)")
        return _save(fig, path)


def _inertia(path: Path, s: Series, f: str, fig_no: int, window: tuple[float, float]) -> Path:
    """The ratios with their ±3σ bands over the run (top) and, where the truth is known,
    their errors over the Table 3 window (bottom), where a few hundredths are what is read."""
    r = s.rot[f]
    est, sig = r["ratios"], r["ratios_sig"]
    true = s.truth.ratios_tgt
    known = bool(np.all(np.isfinite(true)))
    win = (s.t >= window[0]) & (s.t <= window[1])
    with _style():
        if known and win.any():
            fig, (ax, ax_e) = plt.subplots(2, 1, figsize=(8, 6.5), height_ratios=(2, 1))
        else:
            fig, ax = plt.subplots(figsize=(8, 4.5))
        for i, n in enumerate(RATIO_NAMES):
            c = f"C{i}"
            ax.plot(s.t, est[:, i], color=c, label=f"{n}/Ixx")
            ax.fill_between(s.t, est[:, i] - 3 * sig[:, i], est[:, i] + 3 * sig[:, i],
                            color=c, alpha=0.12, lw=0)
            if np.isfinite(true[i]):
                ax.axhline(true[i], color=c, ls="--", lw=0.8)
        ax.axvspan(*window, color="0.85", alpha=0.5, lw=0, label="Table 3 window")
        if known:
            ax.set_ylim(true.min() - 0.6, true.max() + 0.6)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("inertia ratio [-]")
        ax.legend(loc="upper right", ncol=3)
        ax.set_title(f"Fig. {fig_no}: inertia ratios, {f.upper()} (Σf,0 axes; dashed: truth, "
                     "band ±3σ)")
        if known and win.any():
            err = est - true
            for i in range(len(RATIO_NAMES)):
                ax_e.plot(s.t[win], err[win, i], color=f"C{i}")
            ax_e.axhline(0.0, color="k", lw=0.6)
            top, _ = _error_limits([err[:, i] for i in range(len(RATIO_NAMES))], [], win)
            ax_e.set_ylim(-top, top)
            ax_e.set_xlim(*window)
            ax_e.set_xlabel("time [s]")
            ax_e.set_ylabel("estimate − truth [-]")
            ax_e.set_title(f"errors over the Table 3 window, {window[0]:g}-{window[1]:g} s "
                           "(colours as above)")
        fig.tight_layout()
        return _save(fig, path)


def _nees(path: Path, s: Series) -> Path:
    series = [("KF", s.kf_nees, 9, "C4")] + [(f.upper(), s.rot[f]["nees"], 11, FILTER_COLORS[f])
                                            for f in FILTERS]
    with _style():
        fig, axes = plt.subplots(len(series), 1, figsize=(8, 6.5), sharex=True)
        for ax, (name, v, dof, c) in zip(axes, series):
            lo, hi = chi2_band(dof)
            ax.semilogy(s.t, v, color=c, lw=0.7)
            ax.axhline(dof, color="k", ls="-", lw=0.6)
            ax.axhspan(lo, hi, color="g", alpha=0.12)
            ax.set_ylabel(f"{name} NEES [-]")
            ax.set_title(f"{name}: {dof} states", loc="left", fontsize=8)
        handles = [plt.Line2D([], [], color="0.4", lw=0.7, label="NEES"),
                   plt.Line2D([], [], color="k", lw=0.6, label="its dof (the states)"),
                   plt.Rectangle((0, 0), 1, 1, color="g", alpha=0.12,
                                 label="95 % χ² band, 1 run")]
        fig.legend(handles=handles, loc="upper center", ncol=3, bbox_to_anchor=(0.5, 0.955),
                   frameon=False)
        axes[-1].set_xlabel("time [s]")
        fig.suptitle("Normalised estimation error squared (single run)", y=0.995)
        return _save(fig, path)


def detections_figure(run: RunData, path: Path, assoc: dict | None = None,
                      frame: int | None = None) -> Path | None:
    """Detections over one left image with the labelled corners (○); None without images.

    Markers follow the front-end metrics: + on a labelled corner, · a body-fixed point that
    is no labelled corner (MLI texture, inner corners), × a false match (not its track's
    body-fixed point, or off the target's surface).
    """
    images = sorted((run.run_dir / "images" / "left").glob("*.png"))
    if not images or run.meas is None:
        return None
    import cv2
    frames = run.meas["frame"].astype(int)
    if frame is None:
        counts = np.bincount(frames)
        frame = int(np.argmax(counts)) if len(counts) else 0
    img_path = run.run_dir / "images" / "left" / f"{frame:06d}.png"
    if not img_path.exists():
        img_path = images[min(frame, len(images) - 1)]
    img = cv2.imread(str(img_path), cv2.IMREAD_UNCHANGED).astype(float)
    if img.ndim == 3:
        img = img[..., ::-1].mean(axis=2)
    img /= max(img.max(), 1.0)
    rows = frames == frame
    with _style():
        fig, ax = plt.subplots(figsize=(7, 7))
        ax.imshow(img, cmap="gray", vmin=0, vmax=np.quantile(img, 0.999) or 1.0)
        ax.grid(False)
        if run.labels is not None:
            lab = (run.labels.frame == frame) & run.labels.vis_left
            ax.scatter(*run.labels.uv_left[lab].T, s=40, facecolors="none", edgecolors="lime",
                       lw=0.8, label="labelled corner (truth)")
        labelled = np.zeros(rows.sum(), bool)
        if assoc is not None:
            labelled = ((assoc["corner_left"] >= 0)
                        & (assoc["corner_right"] == assoc["corner_left"])
                        & (assoc["track_corner"] == assoc["corner_left"]))[rows]
        from pipeline.evaluate import track_points
        true_row = track_points(run).true_row[rows]
        u, v, ids = run.meas["u_left"][rows], run.meas["v_left"][rows], run.meas["id"][rows]
        on = true_row & labelled
        other = true_row & ~labelled
        ax.scatter(u[on], v[on], marker="+", s=50, c="cyan", lw=0.8,
                   label="detection on a labelled corner")
        ax.scatter(u[other], v[other], marker=".", s=30, c="orange",
                   label="body-fixed, not a labelled corner")
        ax.scatter(u[~true_row], v[~true_row], marker="x", s=50, c="red", lw=0.8,
                   label="false match")
        for x, y, i in zip(u, v, ids):
            ax.annotate(str(int(i)), (x, y), xytext=(4, 4), textcoords="offset points",
                        color="yellow", fontsize=6)
        H, W = img.shape[:2]
        if len(u):                     # the detections with a margin, inside the image
            pad = 0.1 * max(H, W)
            ax.set_xlim(max(u.min() - pad, -0.5), min(u.max() + pad, W - 0.5))
            ax.set_ylim(min(v.max() + pad, H - 0.5), max(v.min() - pad, -0.5))
        ax.set_xlabel("u [px]")
        ax.set_ylabel("v [px]")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2, frameon=False)
        ax.set_title(f"Detections over left image, frame {frame} (t = "
                     f"{run.meas['t'][rows][0] if rows.any() else float('nan'):.1f} s)")
        return _save(fig, path)


def make_figures(run_dir: str | Path, run: RunData | None = None, s: Series | None = None,
                 assoc: dict | None = None) -> list[Path]:
    """Write every figure of a run into ``run_dir/figures``; returns their paths."""
    run_dir = Path(run_dir)
    if run is None or s is None:
        run, s, assoc = run_series(run_dir)
    out = run_dir / "figures"
    ev = run.scn.evaluation
    t = s.t
    tr_win = (ev.convergence_s, float(t[-1]))
    rot_win = tuple(ev.rotation_window_s)
    paths = [_attitude_determination(out / FIGURES[0], s, "triad", 3),
             _attitude_determination(out / FIGURES[1], s, "quest", 4),
             _error_figure(out / FIGURES[2], t, [("KF", 1e3 * s.pos_err, 1e3 * s.pos_sig, "C0")],
                           "mm", "δρ", "Fig. 5: relative position error (target LVLH)", tr_win),
             _error_figure(out / FIGURES[3], t, [("KF", 1e3 * s.vel_err, 1e3 * s.vel_sig, "C0")],
                           "mm/s", "δρ̇", "Fig. 6: relative velocity error (target LVLH)", tr_win),
             _mass_centre(out / FIGURES[4], s, rot_win)]
    deg = np.rad2deg
    paths.append(_error_figure(
        out / FIGURES[5], t, [(f.upper(), deg(s.rot[f]["att_err"]), deg(s.rot[f]["att_sig"]),
                               FILTER_COLORS[f]) for f in FILTERS],
        "deg", "δθ", "Fig. 8: attitude error, EKF vs UKF (tgt axes)", rot_win))
    paths.append(_error_figure(
        out / FIGURES[6], t, [(f.upper(), deg(s.rot[f]["omega_err"]), deg(s.rot[f]["omega_sig"]),
                               FILTER_COLORS[f]) for f in FILTERS],
        "deg/s", "δω", "Fig. 9: angular-velocity error, EKF vs UKF (tgt axes)", rot_win))
    paths.append(_inertia(out / FIGURES[7], s, "ekf", 10, tuple(ev.inertia_window_s)))
    paths.append(_inertia(out / FIGURES[8], s, "ukf", 11, tuple(ev.inertia_window_s)))
    paths.append(_nees(out / FIGURES[9], s))
    if (attitude_and_noise(run.scn, run.mode)[0] == "rigid"      # what the filters took
            and np.isfinite(s.rigid_err).all(axis=1).sum() > 1):
        paths.append(_attitude_determination(out / RIGID_FIGURE, s, "rigid", None))
    det = detections_figure(run, out / "detections.png", assoc)
    if det is not None:
        paths.append(det)
    return paths
