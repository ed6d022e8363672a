"""Figures equivalent to the paper's Figures 3-11, plus NEES and detections, as PNG.

Every figure is drawn from :class:`pipeline.evaluate.Series` (errors against the truth in
the filters' frames) with the filters' own ±3σ bounds.  Figures 5-11 show the whole run on
the left and the evaluation window on the right, so that both the initial transient and
the steady-state accuracy the paper quotes can be read.  A window is clipped to the run's
samples (:func:`clip_window`).  One the run holds no data in is left empty where the left
column is the whole run's error already (Figures 5, 6, 8, 9), and drawn over the whole run
where the left column is the estimate (7, 10, 11); its title says so either way.
matplotlib's Agg backend, 150 dpi.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import LogFormatter  # noqa: E402

from pipeline.evaluate import (FILTERS, RATIO_NAMES, RunData, Series, chi2_band,  # noqa: E402
                               MAP_TURN_SMOOTH_S, map_turn, robust_std, run_series,
                               window_cut_short, window_in_run)
from pipeline.estimation import attitude_and_noise  # noqa: E402
from pipeline.io import atomic_path  # noqa: E402

DPI = 150
AXIS_COLORS = ("#1f77b4", "#d62728", "#2ca02c")
FILTER_COLORS = {"ekf": "#ff7f0e", "ukf": "#1f77b4"}
# ±3σ lines of the 1st, 2nd curve of a panel: (linestyle, linewidth, zorder). Where two
# filters' bounds coincide the dotted one lies over the dashed one and both still show.
BOUND_STYLES = (("--", 0.7, 2.0), (":", 1.2, 2.5))
WINDOW_SHADE = dict(color="0.85", alpha=0.5, lw=0)
STYLE = {"font.size": 9, "axes.grid": True, "grid.alpha": 0.3, "axes.titlesize": 10,
         "legend.fontsize": 8, "lines.linewidth": 1.0, "figure.dpi": DPI,
         "savefig.dpi": DPI, "savefig.bbox": "tight"}
FIGURES = ("fig03_triad_attitude_error.png", "fig04_quest_attitude_error.png",
           "fig05_position_error.png", "fig06_velocity_error.png", "fig07_mass_centre.png",
           "fig08_attitude_error_ekf_ukf.png", "fig09_rate_error_ekf_ukf.png",
           "fig10_inertia_ratios_ekf.png", "fig11_inertia_ratios_ukf.png", "nees.png")
RIGID_FIGURE = "rigid_attitude_error.png"     # where the filters take the rigid fit (rendered mode)
MAP_TURN_FIGURE = "map_frame_turn.png"        # the map frame the rigid fit measured in (rendered)


@contextmanager
def _style():
    with plt.rc_context(STYLE):
        yield


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def _minus(text: str) -> str:
    """``text`` with its hyphen-minus signs as the typographic minus the tick labels use."""
    return text.replace("-", "−")


NOTE_CORNERS = ((0.01, 0.03, "left", "bottom"), (0.99, 0.03, "right", "bottom"),
                (0.01, 0.97, "left", "top"), (0.99, 0.97, "right", "top"))


def _line_points(ax) -> np.ndarray:
    """(M, 2) points along the lines of ``ax`` in axes coordinates (a line of few vertices,
    such as an axhline, sampled along its length)."""
    pts = []
    for line in ax.get_lines():
        xy = line.get_transform().transform(np.asarray(line.get_xydata(), float))
        xy = ax.transAxes.inverted().transform(xy)
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if 1 < len(xy) < 50:
            u = np.linspace(0.0, 1.0, 200) * (len(xy) - 1)
            k = np.minimum(u.astype(int), len(xy) - 2)
            xy = xy[k] + (u - k)[:, None] * (xy[k + 1] - xy[k])
        pts.append(xy)
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def _note(ax, text: str) -> None:
    """A small grey note (what runs off an axis's scale) in the corner of ``ax`` its lines
    cross least, the lower left where it is free; call it once the limits are set."""
    ax.get_xlim(), ax.get_ylim()                     # the limits autoscaling settles on
    fig = ax.figure
    w_pt, h_pt = (ax.bbox.width * 72 / fig.dpi, ax.bbox.height * 72 / fig.dpi)
    w, h = min(len(text) * 3.9 / max(w_pt, 1.0), 1.0), min(10.0 / max(h_pt, 1.0), 1.0)
    pts = _line_points(ax)

    def crossing(corner):
        x, y, ha, va = corner
        x0 = x if ha == "left" else x - w
        y0 = y if va == "bottom" else y - h
        return int(np.sum((pts[:, 0] >= x0) & (pts[:, 0] <= x0 + w)
                          & (pts[:, 1] >= y0) & (pts[:, 1] <= y0 + h)))

    x, y, ha, va = min(NOTE_CORNERS, key=crossing)   # ties: the first, the lower left
    ax.text(x, y, text, transform=ax.transAxes, ha=ha, va=va, fontsize=7, color="0.3",
            bbox=dict(fc="white", ec="none", alpha=0.8, pad=1))


def _off_scale(ax, peak: float, unit: str) -> None:
    amount = f"{peak:.0f}" if peak >= 100 else f"{peak:.3g}"
    _note(ax, f"±3σ off-scale, up to {amount} {unit}".rstrip())


def plain_number(x: float) -> str:
    """``x`` to 3 significant digits without an exponent where it is 0.001 … 10⁶:
    40, 1234, 0.05 (not 4e+01, 1.23e+03)."""
    if 1e-3 <= abs(x) < 1e6:
        return f"{x:.0f}" if abs(x) >= 100 else f"{float(f'{x:.3g}'):g}"
    return f"{x:.3g}"


class PlainLogFormatter(LogFormatter):
    """Log-axis tick labels as plain numbers (40, 0.1, 10000: :func:`plain_number`), never
    4×10¹; the ticks labelled are those matplotlib's own log formatter labels."""

    def __call__(self, x, pos=None):
        return plain_number(x) if super().__call__(x, pos) else ""


def plain_log_ticks(ax) -> None:
    """Label the y axis of a log-scale ``ax`` in plain numbers (:class:`PlainLogFormatter`)."""
    ax.yaxis.set_major_formatter(PlainLogFormatter(labelOnlyBase=False))
    ax.yaxis.set_minor_formatter(PlainLogFormatter(labelOnlyBase=False))


@dataclass(frozen=True)
class Window:
    """An evaluation window clipped to a run's samples.

    nominal : (start, end) [s] — the scenario's window; end inf: to the run's end.
    mask : (N,) bool — the samples inside it.
    span : (first, last) time [s] of those samples, or None with fewer than two (a window
    the run ends before, or one reversed): it is then no window to draw.
    cut : the run ends (or starts) inside the nominal window, so ``span`` is shorter.
    """

    nominal: tuple[float, float]
    mask: np.ndarray
    span: tuple[float, float] | None
    cut: bool

    @property
    def panel_mask(self) -> np.ndarray:
        """The samples a window panel shows: the window's, or the whole run's without one."""
        return self.mask if self.span is not None else np.ones(len(self.mask), bool)

    def empty_label(self, name: str = "window") -> str:
        """The title of a window panel left empty: "no data in the 200–250 s window"."""
        a, b = self.nominal
        return (f"no data from {a:g} s on" if np.isinf(b)
                else f"no data in the {a:g}–{b:g} s {name}")

    def label(self, name: str = "window") -> str:
        """A panel title: "window 50–300 s", "window 50–300 s, data 50–60 s", or
        "whole run (no data in the 50–300 s window)"."""
        a, b = self.nominal
        if self.span is None:
            return f"whole run ({self.empty_label(name)})"
        s0, s1 = self.span
        text = f"{name} {a:g}–{(s1 if np.isinf(b) else b):g} s"
        if self.cut:
            text += f", data {s0:g}–{s1:g} s"
        return text


def clip_window(t: np.ndarray, window: tuple[float, float]) -> Window:
    """The samples of ``t`` (N,) [s] inside ``window`` (start, end) [s] (:class:`Window`;
    the span is :func:`pipeline.evaluate.window_in_run`'s, the one metrics.json gives)."""
    a, b = float(window[0]), float(window[1])
    t = np.asarray(t, float)
    mask = (t >= a) & (t <= b)
    got = window_in_run(a, b, t)
    if got is None or not got[1] > got[0]:           # one sample is no span to draw
        return Window((a, b), mask, None, False)
    return Window((a, b), mask, (got[0], got[1]), window_cut_short(a, b, t))


def _panels_legend_and_title(fig, axes, title: str) -> None:
    """One legend (the first panel's entries) above a grid of panels, time on the bottom
    row."""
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


def _estimate_limits(values: list[np.ndarray], lines: list[np.ndarray],
                     spread: float = 3.0) -> tuple[float, float, bool]:
    """(low, high, clipped) of an estimate axis: it holds ``values`` (the estimate, the
    truth and a margin about it) and the ±3σ ``lines`` (estimate ∓ 3σ), unless those
    reach more than ``spread`` times as far as the values and the lines' medians do (the
    start's P0): the axis is then cut there, as :func:`_error_limits` cuts an error axis."""
    def finite(parts):
        v = np.concatenate([np.ravel(p) for p in parts]) if parts else np.zeros(0)
        return v[np.isfinite(v)]
    core = finite(values + [np.atleast_1d(np.nanmedian(ln)) for ln in lines
                            if np.isfinite(ln).any()])
    full = np.concatenate([core, finite(lines)])
    if len(core) == 0:
        return -1.0, 1.0, False
    lo, hi = core.min(), core.max()
    clipped = (full.max() - full.min()) > spread * (hi - lo)
    if not clipped:
        lo, hi = full.min(), full.max()
    pad = 0.04 * (hi - lo) if hi > lo else 1.0
    return lo - pad, hi + pad, bool(clipped)


def _bounds(ax, t, centre, sig3, color, k: int = 0, label: str | None = None) -> None:
    """``centre`` ± ``sig3`` in the style of a panel's ``k``-th curve (BOUND_STYLES)."""
    ls, lw, z = BOUND_STYLES[min(k, len(BOUND_STYLES) - 1)]
    ax.plot(t, centre + sig3, color=color, ls=ls, lw=lw, zorder=z, label=label)
    ax.plot(t, centre - sig3, color=color, ls=ls, lw=lw, zorder=z)


def _error_figure(path: Path, t: np.ndarray, curves: list[tuple[str, np.ndarray, np.ndarray | None, str]],
                  unit: str, quantity: str, title: str, window: tuple[float, float],
                  n_scale: int | None = None) -> Path:
    """3 rows (x, y, z) × 2 columns (whole run, window) of errors with their ±3σ bounds.

    curves: (label, err (N, 3), sig (N, 3) or None, colour), already in display units; a
    second curve's bounds are dotted over the first's dashed ones (BOUND_STYLES).
    n_scale: the axes are scaled to the first n_scale curves (None: all, and the whole
    run's column scales itself); the others are drawn beneath them and may leave the axis.
    window: (start, end) [s], end inf for the run's end; clipped to the run
    (:func:`clip_window`).  An axis whose bound peaks far above its errors is cut
    (:func:`_error_limits`) and says how far the bound goes.
    """
    win = clip_window(t, window)
    spans = (np.ones(len(t), bool), win.panel_mask)
    with _style():
        fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex="col")
        for i, a in enumerate("xyz"):
            for col, span in enumerate(spans):
                ax = axes[i, col]
                if col == 1 and win.span is None:
                    # the left column is the whole run already: say the window is empty
                    # rather than draw it twice
                    if len(t) > 1:
                        ax.set_xlim(t[0], t[-1])
                    ax.set_yticks([])
                    text = "fewer than two samples in the window"
                    if len(t) and t[-1] < win.nominal[0]:
                        text += f"\n(the run ends at {t[-1]:g} s)"
                    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center",
                            va="center", color="0.4")
                    continue
                scaled = curves if n_scale is None else curves[:n_scale]
                for k, (label, err, sig, color) in enumerate(curves):
                    ax.plot(t, err[:, i], color=color, label=f"{label} error",
                            zorder=2 if k < len(scaled) else 1)
                    if sig is not None:
                        _bounds(ax, t, 0.0, 3 * sig[:, i], color, k, f"{label} ±3σ")
                ax.set_ylabel(f"{quantity} {a} [{unit}]")
                if col == 1 and win.span is not None:
                    ax.set_xlim(*win.span)
                sigs = [c[2][:, i] for c in scaled if c[2] is not None]
                top, clipped = _error_limits([c[1][:, i] for c in scaled], sigs, span)
                if col == 1 or clipped or n_scale is not None:   # else it scales itself
                    ax.set_ylim(-top, top)
                if clipped:
                    peak = max(np.nanmax(3 * sg[span]) for sg in sigs
                               if np.isfinite(sg[span]).any())
                    _off_scale(ax, peak, unit)
        axes[0, 0].set_title("whole run")
        axes[0, 1].set_title(win.label() if win.span is not None else win.empty_label())
        fig.subplots_adjust(wspace=0.25)
        _panels_legend_and_title(fig, axes, title)
        return _save(fig, path)


def _determination_limits(e: np.ndarray) -> tuple[float, float, int] | None:
    """(low, high, frames outside) of a single-frame error axis whose outlier frames — more
    than 9 sample σ from the median — would set its scale; None where there are none. The
    axis is then the median ± 1.15 × max(3 sample σ, 6 robust σ)."""
    sd = e.std(ddof=1)
    mid = np.median(e)
    robust = robust_std(e)
    if sd == 0.0 or np.abs(e - mid).max() <= 9 * sd:
        return None
    half = 1.15 * max(3 * sd, 6 * robust)
    return mid - half, mid + half, int(np.sum(np.abs(e - mid) > half))


def _attitude_determination(path: Path, s: Series, name: str, fig_no: int | None) -> Path:
    """Single-frame attitude errors with the sample mean ± 3 sample σ (dotted, about the
    mean: a biased error sits inside them); the mean, σ and the robust σ (1.4826 × the
    median absolute deviation, since a few frames with few points can set the sample σ)
    above each panel. Where such frames lie far out the axis is cut and says how many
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
                mean, sd = e.mean(), e.std(ddof=1)
                robust = robust_std(e)
                ax.axhline(mean, color="k", lw=0.6)
                ax.axhline(mean + 3 * sd, color="k", ls=":", lw=0.7)
                ax.axhline(mean - 3 * sd, color="k", ls=":", lw=0.7)
                ax.set_title(_minus(f"mean {mean:.3f}°, σ {sd:.3f}°, robust σ {robust:.3f}°"),
                             loc="right", fontsize=8, pad=3)
                cut = _determination_limits(e)
                if cut is not None and cut[2]:
                    lo, hi = min(cut[0], mean - 3.3 * sd), max(cut[1], mean + 3.3 * sd)
                    ax.set_ylim(lo, hi)        # the dotted lines stay in view
                    n_out = int(np.sum((e < lo) | (e > hi)))
                    worst = e[np.argmax(np.abs(e - np.median(e)))]
                    _note(ax, _minus(f"{n_out} frame(s) off-scale, the farthest at {worst:.3g}°"))
            ax.set_ylabel(f"δθ {a} [deg]")
        axes[-1].set_xlabel("time [s]")
        label = "rigid fit of the mapped points" if name == "rigid" else name.upper()
        prefix = f"Fig. {fig_no}: " if fig_no is not None else ""
        fig.suptitle(f"{prefix}attitude determination error, {label}\n"
                     "(q_tgt_from_eci, tgt axes; solid: sample mean, dotted: mean ± 3 sample σ)")
        fig.tight_layout()
        return _save(fig, path)


def _estimate_and_error(ax, ax_e, t, est, sig, true, win: Window, color, unit: str,
                        margin: float) -> None:
    """One row of Figs. 7, 10, 11: ``est`` ± 3 ``sig`` and ``true`` over the run on ``ax``
    (holding the truth ± ``margin``, cut with a note where the bounds dwarf it:
    :func:`_estimate_limits`), and est − true ± 3σ over ``win`` on ``ax_e`` (hidden where
    the truth is unknown)."""
    ax.plot(t, est, color=color, label="estimate")
    _bounds(ax, t, est, 3 * sig, color, label="±3σ")
    values = [est] + ([np.array([true - margin, true + margin])] if np.isfinite(true) else [])
    lo, hi, clipped = _estimate_limits(values, [est - 3 * sig, est + 3 * sig])
    ax.set_ylim(lo, hi)
    if np.isfinite(true):
        ax.axhline(true, color="k", lw=0.8, label="true")
    off = (est - 3 * sig < lo) | (est + 3 * sig > hi)
    if clipped and off.any():
        _off_scale(ax, np.nanmax(3 * sig[off]), unit)
    if not np.isfinite(true):
        ax_e.set_visible(False)
        return
    err = est - true
    span = win.panel_mask
    ax_e.plot(t, err, color=color)
    _bounds(ax_e, t, 0.0, 3 * sig, color)
    ax_e.axhline(0.0, color="k", lw=0.6)
    if win.span is not None:
        ax_e.set_xlim(*win.span)
    if span.any():
        top, clipped = _error_limits([err], [sig], span)
        ax_e.set_ylim(-top, top)
        if clipped:
            _off_scale(ax_e, np.nanmax(3 * sig[span]), unit)


def _error_title(win: Window, name: str = "window") -> str:
    """The title of an estimate − truth column over ``win`` (two lines where it has no
    data, which takes longer to say)."""
    return f"estimate − truth{chr(10) if win.span is None else ', '}{win.label(name)}"


def _mass_centre(path: Path, s: Series, window: tuple[float, float]) -> Path:
    """b against the truth over the run (left) and its error over ``window`` (right, the
    steady state's window: millimetres are read there)."""
    b = 1e3 * s.b_est
    sig = 1e3 * s.b_sig
    win = clip_window(s.t, window)
    with _style():
        fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex="col")
        for i, a in enumerate("xyz"):
            ax, ax_e = axes[i]
            _estimate_and_error(ax, ax_e, s.t, b[:, i], sig[:, i], 1e3 * s.truth.b_tgt[i], win,
                                AXIS_COLORS[i], "mm", margin=60.0)
            ax.set_ylabel(f"b {a} [mm]")
            ax_e.set_ylabel(f"error {a} [mm]")
        axes[0, 0].set_title("estimate, whole run")
        axes[0, 1].set_title(_error_title(win))
        fig.subplots_adjust(top=0.88 if win.span is not None else 0.85,   # a 2-line title
                            wspace=0.25)
        _panels_legend_and_title(fig, axes, "Fig. 7: mass-centre offset b = o_t→o_r (tgt axes)")
        return _save(fig, path)


def _inertia(path: Path, s: Series, f: str, fig_no: int, window: tuple[float, float]) -> Path:
    """One row per ratio: the estimate with its ±3σ lines against the truth over the run
    (left, the Table 3 window shaded) and, where the truth is known, its error with ±3σ
    over that window (right), where a few hundredths are what is read."""
    r = s.rot[f]
    est, sig = r["ratios"], r["ratios_sig"]
    true = s.truth.ratios_tgt
    win = clip_window(s.t, window)
    color = FILTER_COLORS[f]
    n = len(RATIO_NAMES)
    with _style():
        fig, axes = plt.subplots(n, 2, figsize=(10, 1.7 * n + 1.2), sharex="col")
        for i, name in enumerate(RATIO_NAMES):
            ax, ax_e = axes[i]
            _estimate_and_error(ax, ax_e, s.t, est[:, i], sig[:, i], true[i], win, color, "",
                                margin=0.05)
            if win.span is not None:
                ax.axvspan(*win.span, **WINDOW_SHADE, label="Table 3 window")
            ax.set_ylabel(f"{name}/Ixx [-]")
            ax_e.set_ylabel("error [-]")
        axes[0, 0].set_title("estimate, whole run")
        axes[0, 1].set_title(_error_title(win, "Table 3 window"))
        fig.subplots_adjust(top=0.895 if win.span is not None else 0.875, wspace=0.3)
        _panels_legend_and_title(fig, axes, f"Fig. {fig_no}: inertia ratios, {f.upper()} "
                                 "(Σf,0 axes)")
        return _save(fig, path)


def _nees(path: Path, s: Series) -> Path:
    series = [("KF", s.kf_nees, 9, "C4")] + [(f.upper(), s.rot[f]["nees"], 11, FILTER_COLORS[f])
                                            for f in FILTERS]
    with _style():
        fig, axes = plt.subplots(len(series), 1, figsize=(8, 6.5), sharex=True)
        handles = []
        for ax, (name, v, dof, c) in zip(axes, series):
            lo, hi = chi2_band(dof)
            handles += ax.semilogy(s.t, v, color=c, lw=0.7, label=f"{name} NEES")
            ax.axhline(dof, color="k", ls="-", lw=0.6)
            ax.axhspan(lo, hi, color="g", alpha=0.12)
            plain_log_ticks(ax)
            ax.set_ylabel(f"{name} NEES [-]")
            ax.set_title(f"{name}: {dof} states", loc="left", fontsize=8)
        handles += [plt.Line2D([], [], color="k", lw=0.6, label="its dof (the states)"),
                    plt.Rectangle((0, 0), 1, 1, color="g", alpha=0.12,
                                  label="95 % χ² band, 1 run")]
        fig.legend(handles=handles, loc="upper center", ncol=len(handles),
                   bbox_to_anchor=(0.5, 0.955), frameon=False)
        axes[-1].set_xlabel("time [s]")
        fig.suptitle("Normalised estimation error squared (single run)", y=0.995)
        return _save(fig, path)


def _label_offsets(u: np.ndarray, v: np.ndarray, ax, size_pt: float = 7.0
                   ) -> list[tuple[float, float]]:
    """Where [points from its point] to put each point's id label so that no two labels
    overlap: above right of the point, else below right, above left or below left, else
    as few lines below the first of those as it takes (a label is taken as 2.5 ×
    ``size_pt`` wide — 4 digits of 6 pt text — and ``size_pt`` high).  The axes' limits
    must be set: an image's equal aspect is applied here before the scale is taken."""
    ax.apply_aspect()
    fig = ax.figure
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    bbox = ax.get_window_extent()
    pt_u = bbox.width / max(abs(x1 - x0), 1e-9) * 72.0 / fig.dpi     # points per px
    pt_v = bbox.height / max(abs(y1 - y0), 1e-9) * 72.0 / fig.dpi
    w, h = 2.5 * size_pt, size_pt
    tries = [(4.0, 4.0), (4.0, -4.0 - h), (-4.0 - w, 4.0), (-4.0 - w, -4.0 - h)]
    placed: list[tuple[float, float]] = []   # labels' lower-left corners [points]
    out = []
    for x, y in zip(u, v):
        px, py = x * pt_u, -y * pt_v          # image axes: v grows downwards

        def free(dx: float, dy: float) -> bool:
            return all(abs(px + dx - qx) >= w or abs(py + dy - qy) >= h for qx, qy in placed)

        off = next((o for o in tries if free(*o)), None)
        if off is None:
            dy = tries[1][1]
            while not free(4.0, dy):
                dy -= h
            off = (4.0, dy)
        placed.append((px + off[0], py + off[1]))
        out.append(off)
    return out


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
        H, W = img.shape[:2]
        if len(u):                     # the detections with a margin, inside the image
            pad = 0.1 * max(H, W)
            ax.set_xlim(max(u.min() - pad, -0.5), min(u.max() + pad, W - 0.5))
            ax.set_ylim(min(v.max() + pad, H - 0.5), max(v.min() - pad, -0.5))
        for x, y, i, off in zip(u, v, ids, _label_offsets(u, v, ax)):
            ax.annotate(str(int(i)), (x, y), xytext=off, textcoords="offset points",
                        color="yellow", fontsize=6)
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
    tr_win = (ev.convergence_s, np.inf)             # to the run's end (clip_window)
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
    turn, slow = map_turn(run, s) or (None, None)
    if turn is not None and np.isfinite(turn).all(axis=1).sum() > 1:
        paths.append(_error_figure(
            out / MAP_TURN_FIGURE, t, [("UKF attitude", deg(s.rot["ukf"]["att_err"]), None,
                                        FILTER_COLORS["ukf"]),
                                       (f"map frame ({MAP_TURN_SMOOTH_S:g} s median)",
                                        deg(slow), None, "k"),
                                       ("map frame (each fit)", deg(turn), None, "0.75")],
            "deg", "δθ", "The map frame the rigid fit measured in against Σf,0, beside the "
            "UKF's attitude (tgt axes)", rot_win, n_scale=2))
    det = detections_figure(run, out / "detections.png", assoc)
    if det is not None:
        paths.append(det)
    return paths
