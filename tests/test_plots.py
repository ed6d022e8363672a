"""Figures read as a paper's would: evaluation windows clipped to the run (no matplotlib
warning, no reversed axis, a title that says when a window holds no data), single-frame
errors with their ±3σ about the mean, every ±3σ line either in view or noted off-scale,
two filters' coinciding bounds both visible, one panel per inertia ratio, legends that
match their lines, and plain log-axis numbers with the averaged window marked."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.lines import Line2D
from matplotlib.text import Text

from pipeline import plots
from pipeline.evaluate import FILTERS, RATIO_NAMES, run_series
from pipeline.montecarlo import consistency_figure
from pipeline.truth import simulate_truth
from scenes.config import PAPER_SCENARIO, load_scenario
from test_evaluate import make_fake_run


@pytest.fixture
def figures(monkeypatch):
    """{file name: figure} of every figure pipeline.plots saves while the test runs."""
    saved = {}
    real_save = plots._save

    def keep(fig, path):
        fig.canvas.draw()                         # tick labels and extents as written
        saved[path.name] = fig
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    return saved


def _texts(ax) -> list[str]:
    return [t.get_text() for t in ax.texts]


def _bound_lines(ax, ls) -> list[Line2D]:
    return [ln for ln in ax.get_lines() if ln.get_linestyle() == ls]


@pytest.mark.parametrize("duration_s", [3.0, 20.0, 60.0])
def test_windows_are_clipped_to_the_run(tmp_path, figures, duration_s):
    # the paper's windows (translation from 20 s, rotation 50–300 s, inertia 200–250 s) in
    # a 3 s run (reversed: 20→3), a 20 s run (one sample: matplotlib warned of identical
    # xlims) and a 60 s run (rotation window cut short at 60 s)
    scn = load_scenario(PAPER_SCENARIO).with_overrides(**{
        "run.duration_s": duration_s, "run.camera_rate_hz": 2.0})
    make_fake_run(tmp_path, scn, simulate_truth(scn))
    run, s, assoc = run_series(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")            # any warning while drawing fails the test
        plots.make_figures(tmp_path, run, s, assoc)
    t_end = float(s.t[-1])
    for name in plots.FIGURES[2:9]:               # the figures with a window column
        right = figures[name].axes[1]             # row 0, window column
        lo, hi = right.get_xlim()
        assert lo < hi, name                      # never a reversed or degenerate axis
        assert hi <= t_end + 0.05 * t_end, name   # spans the data, not the nominal window
        title = right.get_title()
        if name in plots.FIGURES[2:4]:            # translation: from convergence_s = 20 s
            has_data = duration_s > 20.0
        elif name in plots.FIGURES[7:9]:          # inertia: 200–250 s
            has_data = False
        else:                                     # rotation: 50–300 s
            has_data = duration_s > 50.0
        assert ("no data" in title) is (not has_data), (name, title)
        if not has_data and name in plots.FIGURES[2:4] + plots.FIGURES[5:7]:
            # the left column is the whole run's error: the empty window is not drawn again
            said = _texts(right)[0]
            assert not right.get_lines() and said.startswith("fewer than two samples in the")
            start = 20.0 if name in plots.FIGURES[2:4] else 50.0
            assert ("the run ends at" in said) is (t_end < start), said
        elif not has_data:                        # beside the estimate: the whole run's error
            assert right.get_lines(), name
        if has_data and name not in plots.FIGURES[2:4]:
            assert title.endswith(f"data 50–{t_end:g} s"), (name, title)   # cut at 60 s
            assert lo == pytest.approx(50.0) and hi == pytest.approx(t_end)
        assert "20-3" not in title and "20–3 s" not in title


def test_clip_window_spans_the_samples_inside_it():
    t = np.arange(0.0, 60.05, 0.5)
    full = plots.clip_window(t, (10.0, 40.0))
    assert full.span == (10.0, 40.0) and not full.cut
    assert full.label() == "window 10–40 s"
    cut = plots.clip_window(t, (50.0, 300.0))
    assert cut.span == (50.0, 60.0) and cut.cut
    assert cut.label() == "window 50–300 s, data 50–60 s"
    assert plots.clip_window(t, (20.0, np.inf)).label() == "window 20–60 s"
    for empty in ((200.0, 250.0), (60.0, 300.0), (30.0, 10.0)):   # none, one sample, reversed
        w = plots.clip_window(t, empty)
        assert w.span is None and w.panel_mask.all()
        assert w.label() == f"whole run (no data in the {empty[0]:g}–{empty[1]:g} s window)"
    assert plots.clip_window(t[:7], (20.0, np.inf)).label() == "whole run (no data from 20 s on)"


def test_attitude_determination_bounds_sit_about_the_mean(tmp_path, figures):
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 100.0, 0.1)
    mean_deg = np.array([-4.6, 0.2, 1.0])                     # a biased TRIAD, as in a mis-fit
    sd_deg = np.array([1.75, 0.3, 0.5])
    err_deg = mean_deg + sd_deg * rng.standard_normal((len(t), 3))
    s = SimpleNamespace(t=t, triad_err=np.deg2rad(err_deg))
    plots._attitude_determination(tmp_path / "f.png", s, "triad", 3)
    fig = figures["f.png"]
    for i, ax in enumerate(fig.axes):
        e = err_deg[:, i]
        dotted = sorted(ln.get_ydata()[0] for ln in _bound_lines(ax, ":"))
        m, sd = e.mean(), e.std(ddof=1)
        np.testing.assert_allclose(dotted, [m - 3 * sd, m + 3 * sd], atol=1e-9)
        lo, hi = ax.get_ylim()
        assert lo < m - 3 * sd and m + 3 * sd < hi           # both in view
        (note,) = [c for c in ax.get_children() if isinstance(c, Text)
                   and c.get_text() and c.get_text() == ax.get_title(loc="right")]
        assert f"mean {m:.3f}°".replace("-", "−") in note.get_text()
        assert f"σ {sd:.3f}°" in note.get_text()
        box = note.get_window_extent()                       # the text clears the dotted lines
        for y in dotted:
            y_px = ax.transData.transform((0.0, y))[1]
            assert not box.y0 <= y_px <= box.y1


def test_an_estimate_axis_notes_bounds_that_leave_it(tmp_path, figures):
    # Fig. 7's left column: P0's ±3σ (1 m) dwarfs the estimate's 50 mm wander
    t = np.arange(0.0, 100.0, 0.5)
    sig = 0.002 + 0.33 * np.exp(-t / 3.0)                    # [m]
    b_true = np.array([-0.1, 0.2, -0.3])
    b_est = b_true + 0.05 * np.exp(-t / 30.0)[:, None] * np.array([1.0, -1.0, 0.5])
    s = SimpleNamespace(t=t, b_est=b_est, b_sig=np.column_stack([sig] * 3),
                        truth=SimpleNamespace(b_tgt=b_true))
    plots._mass_centre(tmp_path / "f7.png", s, (50.0, 300.0))
    fig = figures["f7.png"]
    for ax in fig.axes[0::2]:                                 # the left column
        lo, hi = ax.get_ylim()
        ys = np.concatenate([ln.get_ydata() for ln in _bound_lines(ax, "--")])
        in_view = lo <= ys.min() and ys.max() <= hi
        noted = any("off-scale" in text for text in _texts(ax))
        assert in_view or noted
        assert noted                                          # here they leave it
    assert fig.axes[1].get_title() == "estimate − truth, window 50–300 s, data 50–99.5 s"


def test_coinciding_filter_bounds_both_show(tmp_path, figures):
    t = np.linspace(0.0, 100.0, 401)
    sig = np.column_stack([0.1 + 0.5 * np.exp(-t / 10.0)] * 3)
    err = 0.2 * np.sin(t / 9.0)[:, None] * np.ones(3)
    curves = [("EKF", err, sig, plots.FILTER_COLORS["ekf"]),
              ("UKF", 0.9 * err, sig.copy(), plots.FILTER_COLORS["ukf"])]    # same bounds
    plots._error_figure(tmp_path / "f8.png", t, curves, "deg", "δθ", "test", (50.0, 300.0))
    fig = figures["f8.png"]
    (legend,) = fig.legends
    style = {text.get_text(): (h.get_linestyle(), to_rgba(h.get_color()))
             for text, h in zip(legend.get_texts(), legend.legend_handles)}
    assert style["EKF ±3σ"][0] != style["UKF ±3σ"][0]         # told apart by line style
    assert style["EKF ±3σ"][1] != style["UKF ±3σ"][1]
    for ax in fig.axes:
        ekf = [ln for ln in ax.get_lines() if ln.get_label() == "EKF ±3σ"]
        ukf = [ln for ln in ax.get_lines() if ln.get_label() == "UKF ±3σ"]
        assert ekf and ukf
        assert ekf[0].get_linestyle() != ukf[0].get_linestyle()
        assert ukf[0].get_zorder() > ekf[0].get_zorder()        # dotted over dashed


def test_each_inertia_ratio_has_its_panel_with_its_bounds(tmp_path, figures):
    t = np.arange(0.0, 300.0, 1.0)
    true = np.array([0.83, 1.09, 0.21, -0.12, -0.25])
    sig = 0.002 + 0.2 * np.exp(-t / 20.0)[:, None] * np.ones(5)
    est = true + 0.01 * np.cos(t / 25.0)[:, None]
    rot = {"ratios": est, "ratios_sig": sig}
    s = SimpleNamespace(t=t, rot={f: rot for f in FILTERS},
                        truth=SimpleNamespace(ratios_tgt=true))
    plots._inertia(tmp_path / "f10.png", s, "ekf", 10, (200.0, 250.0))
    fig = figures["f10.png"]
    assert not any(ax.collections for ax in fig.axes)        # no filled bands left
    left, right = fig.axes[0::2], fig.axes[1::2]
    assert [ax.get_ylabel() for ax in left] == [f"{n}/Ixx [-]" for n in RATIO_NAMES]
    win = (t >= 200.0) & (t <= 250.0)
    for i, ax in enumerate(right):
        assert ax.get_xlim() == pytest.approx((200.0, 250.0))
        bounds = _bound_lines(ax, "--")
        assert len(bounds) == 2                               # ±3σ of this ratio's error
        np.testing.assert_allclose(sorted(b.get_ydata()[win][0] for b in bounds),
                                   [-3 * sig[win, i][0], 3 * sig[win, i][0]])
        lo, hi = ax.get_ylim()
        assert hi >= 3 * sig[win, i].max()                   # the σ is readable there
    assert right[0].get_title() == "estimate − truth, Table 3 window 200–250 s"


def test_nees_legend_has_the_panels_colours(tmp_path, figures):
    t = np.linspace(0.0, 60.0, 121)
    s = SimpleNamespace(t=t, kf_nees=9 + np.sin(t),
                        rot={f: {"nees": 11 + np.cos(t)} for f in FILTERS})
    plots._nees(tmp_path / "nees.png", s)
    fig = figures["nees.png"]
    (legend,) = fig.legends
    legend_colour = {text.get_text(): to_rgba(h.get_color())
                     for text, h in zip(legend.get_texts(), legend.legend_handles)
                     if isinstance(h, Line2D)}
    for ax, name in zip(fig.axes, ["KF", *(f.upper() for f in FILTERS)]):
        (line,) = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == len(t)]
        assert legend_colour[f"{name} NEES"] == to_rgba(line.get_color())


def _consistency_result(t: np.ndarray, windows: dict) -> dict:
    """A consistency.json-shaped dict (pipeline.montecarlo.monte_carlo) of 4 runs."""
    def stats(dof, per_step, win):
        avg = float(np.mean(per_step[(t >= win[0]) & (t <= win[1])])) if win else None
        return {"dof": dof, "band": [0.6 * dof, 1.5 * dof], "average": avg,
                "n_runs_min": 4, "inside": False, "frac_steps_inside_band": 0.5,
                "n_steps": 10, "per_step": per_step.tolist()}
    filters = {}
    for name, dof in (("kf", 9), ("ekf", 11), ("ukf", 11)):
        win = windows[name]
        nees_k = dof * (1.0 + 3.0 * np.exp(-t / 10.0))        # 9 … 36: less than a decade
        filters[name] = {"nees": stats(dof, nees_k, win), "nis": stats(3, 3.0 + 0 * t, win),
                         "blocks": {}, "window_s": win}
    return {"n_runs": 4, "n_requested": 4, "seeds": [0, 1, 2, 3], "failed_runs": [],
            "measurement_noise": "paper", "initial_estimate": "drawn", "level": 0.95,
            "t": t.tolist(), "runs": [], "filters": filters}


def test_consistency_figure_reads_plainly_and_marks_its_window(tmp_path, monkeypatch):
    closed = []
    real_close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (closed.append(fig), real_close(fig)))
    t = np.arange(0.0, 80.0, 0.5)
    result = _consistency_result(t, {"kf": [20.0, 79.5], "ekf": [50.0, 79.5], "ukf": None})
    consistency_figure(result, tmp_path / "consistency.png")
    (fig,) = closed
    fig.canvas.draw()
    axes = np.array(fig.axes).reshape(3, 2)
    for ax in axes.ravel():
        labels = [lab.get_text() for lab in ax.get_yticklabels() + ax.get_yticklabels(minor=True)]
        assert any(labels)
        for text in filter(None, labels):
            assert "$" not in text and "times" not in text and "^" not in text, text
            float(text)                                    # a plain number: 40, 0.1, 10000
    for (name, win), row in zip([("kf", [20.0, 79.5]), ("ekf", [50.0, 79.5])], axes):
        for ax in row:
            assert len([p for p in ax.patches                # the window, shaded
                        if np.isclose(p.get_x(), win[0])
                        and np.isclose(p.get_x() + p.get_width(), win[1])]) == 1
            assert f"window {win[0]:g}–{win[1]:g} s" in ax.get_title(loc="left")
        assert f"mean {plots.plain_number(result['filters'][name]['nees']['average'])}" \
            in row[0].get_title(loc="left")
    for ax in axes[2]:                                     # the UKF never reached its window
        assert "no steps in its evaluation window" in ax.get_title(loc="left")


@pytest.mark.parametrize("crop", [(0, 2048, 0, 2048), (100, 1900, 800, 1100)])
def test_id_labels_of_detections_close_together_do_not_overlap(crop):
    """Labels as detections_figure draws them, over an image whose crop is square or wide
    (equal aspect: the axes shrink to it when drawn): none overlaps another."""
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(np.zeros((2048, 2048)), cmap="gray")
    x0, x1, y0, y1 = crop
    ax.set_xlim(x0, x1)
    ax.set_ylim(y1, y0)
    u = np.array([500.0, 501.0, 502.0, 500.0, 503.0, 500.0, 1500.0])
    v = np.array([950.0, 950.5, 949.0, 951.0, 950.0, 955.0, 1000.0])
    offs = plots._label_offsets(u, v, ax, size_pt=7.0)
    texts = [ax.annotate(str(1000 + k), (x, y), xytext=o, textcoords="offset points",
                         fontsize=6) for k, (x, y, o) in enumerate(zip(u, v, offs))]
    fig.canvas.draw()
    boxes = [t.get_window_extent() for t in texts]
    plt.close(fig)
    assert offs[-1] == (4.0, 4.0)                 # a label alone: above right of its point
    for i in range(len(boxes)):
        for j in range(i):
            assert not boxes[i].overlaps(boxes[j]), (i, j, offs[i], offs[j])
