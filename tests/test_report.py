"""Report and Monte Carlo: the report builds with every paper figure beside ours, and the
Monte Carlo consistency test accepts a consistent fake and rejects an overconfident one."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from pipeline.evaluate import chi2_band
from pipeline.montecarlo import monte_carlo
from pipeline.plots import FIGURES
from pipeline.report import build_report, predicted_triad_sigma_deg, stated_setup_noise
from pipeline.truth import simulate_truth
from scenes.config import ScenarioError
from test_evaluate import _fake_rendered, make_fake_run, small_scenario


@pytest.fixture(scope="module")
def small():
    scn = small_scenario()
    return scn, simulate_truth(scn)


def test_report_builds_with_paper_figures_and_ours(tmp_path, small):
    scn, truth = small
    make_fake_run(tmp_path / "syn", scn, truth)
    _fake_rendered(tmp_path / "ren", scn, truth)
    build_report(tmp_path / "syn")
    path = build_report(tmp_path / "ren", compare_to={"synthetic": tmp_path / "syn"})
    text = path.read_text()
    m = json.loads((tmp_path / "ren" / "metrics.json").read_text())
    # the paper's figures and ours, side by side
    for paper_value in ("0.27 / 0.11 / 0.26", "2.5 / 5.5 / 3", "0.08 / 0.12 / 0.08", "1.29"):
        assert paper_value in text
    ours = m["translation"]["com_err_mm"]
    assert " / ".join(f"{v:.3g}" for v in ours) in text
    assert "synthetic (synthetic)" in text and "Front end" in text
    # every embedded figure exists
    embedded = re.findall(r"\]\((figures/[^)]+)\)", text)
    assert len(embedded) >= len(FIGURES)
    for rel in embedded:
        assert (tmp_path / "ren" / rel).stat().st_size > 10_000


def test_stated_setup_depth_noise(paper):
    # σ_z = z² √2 σ / (f B) = 8.94² · √2 · 0.5 / (7812.5 · 0.5) m ≈ 14.5 mm at the Table 2 face
    n = stated_setup_noise(paper, 8.94)
    assert n["sigma_depth_mm"] == pytest.approx(8.94 ** 2 * np.sqrt(2) * 0.5 / 3906.25 * 1e3,
                                                abs=1e-9)
    assert n["focal_px"] == pytest.approx(7812.5, abs=1e-9)
    assert 0.5 < n["triad_eq3_phi_deg"] < 3.0       # ~1 degree, not the paper's 0.27


def test_monte_carlo_consistency(tmp_path, small):
    scn, truth = small

    def run_fn(scn_seed, run_dir, scale=1.0):
        make_fake_run(run_dir, scn_seed, truth, rng=np.random.default_rng(scn_seed.run.seed),
                      scale=scale)

    n = 20
    c = monte_carlo(scn, n, tmp_path / "ok", run_fn)
    assert (tmp_path / "ok" / "consistency.json").exists()
    md = (tmp_path / "ok" / "consistency.md").read_text()
    # 3 filters × (NEES, NIS) and 3 × 3 blocks, all consistent; one row per run + median
    assert md.count("| consistent |") == 6 + 9
    runs_table = md.split("Each run's mean NEES")[1].split("\n\n")[1].splitlines()
    assert len(runs_table) == 2 + n + 1 and runs_table[-1].startswith("| median |")
    for f, names in (("kf", ("position", "velocity", "mass_centre")),
                     ("ukf", ("attitude", "rate", "inertia"))):
        blocks = c["filters"][f]["blocks"]
        assert list(blocks) == list(names)
        assert all(b["inside"] for b in blocks.values()), (f, blocks)
    assert c["filters"]["ukf"]["blocks"]["inertia"]["dof"] == 5
    assert [r["seed"] for r in c["per_run"]] == c["seeds"]
    assert np.mean([r["kf"] for r in c["per_run"]]) == pytest.approx(9.0, rel=0.15)
    assert (tmp_path / "ok" / "consistency.png").stat().st_size > 10_000
    # the initial-estimate mode of the runs is recorded and stated
    assert c["initial_estimate"] == scn.montecarlo.initial_estimate == "paper"
    assert "initial estimates 'paper'" in (tmp_path / "ok" / "consistency.md").read_text()
    for f, dof in (("kf", 9), ("ekf", 11), ("ukf", 11)):
        b = c["filters"][f]["nees"]
        assert b["band"] == pytest.approx(list(chi2_band(dof, n)), abs=1e-12)
        assert b["inside"], (f, b["average"], b["band"])
        assert b["frac_steps_inside_band"] >= 0.85
    # a run that fails is reported and left out of the averages
    def flaky(s, d):
        if s.run.seed == 1:
            raise RuntimeError("ukf predict t=3.0s: covariance is not positive definite")
        run_fn(s, d)
    c = monte_carlo(scn, 3, tmp_path / "flaky", flaky, first_seed=0)
    assert c["n_runs"] == 2 and c["seeds"] == [0, 2]
    assert c["failed_runs"][0]["seed"] == 1
    assert "1 of 3 runs failed" in (tmp_path / "flaky" / "consistency.md").read_text()
    # errors 1.5x the stated σ: NEES ≈ 2.25 dof, outside the band
    bad = monte_carlo(scn, n, tmp_path / "bad", lambda s, d: run_fn(s, d, 1.5))
    assert not bad["filters"]["ukf"]["nees"]["inside"]
    assert all(b["average"] > b["band"][1] for b in bad["filters"]["kf"]["blocks"].values())
    assert bad["filters"]["kf"]["nees"]["frac_steps_inside_band"] < 0.2


def test_monte_carlo_refuses_a_foreign_out_and_runs_a_damaged_seed_again(tmp_path, small):
    scn, truth = small
    ran = []

    def run_fn(s, d):
        ran.append(s.run.seed)
        make_fake_run(d, s, truth, rng=np.random.default_rng(s.run.seed))

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "important.txt").write_text("data")
    with pytest.raises(ScenarioError, match="important.txt"):
        monte_carlo(scn, 2, foreign, run_fn, first_seed=0)
    assert [p.name for p in foreign.iterdir()] == ["important.txt"] and not ran
    out = tmp_path / "mc"
    monte_carlo(scn, 2, out, run_fn, first_seed=0)
    est = out / "seed_000001" / "estimates.csv"
    est.write_bytes(est.read_bytes()[:-40])                       # cut short mid-row
    ran.clear()
    said = []
    c = monte_carlo(scn, 2, out, run_fn, first_seed=0, log=said.append)
    assert ran == [1] and c["seeds"] == [0, 1] and not c["failed_runs"]
    assert any(x.startswith("1 of 2 seeds' runs were already in") for x in said), said
    # a call over fewer seeds says which runs of the directory it leaves out
    said.clear()
    c = monte_carlo(scn, 1, out, run_fn, first_seed=0, log=said.append)
    assert c["seeds"] == [0] and ran == [1]
    assert any("also holds seed_000001, not among this call's seeds 0–0" in x for x in said), said


def test_monte_carlo_band_counts_only_the_runs_with_a_value():
    """A filter that stopped in one run leaves NaN from then on: each step is averaged and
    banded over the runs that have a value, the window mean against the fewest runs' band."""
    from pipeline.montecarlo import _stats
    rng = np.random.default_rng(0)
    v = rng.chisquare(11, size=(20, 400))
    v[3, 200:] = np.nan
    st = _stats(v, np.ones(400, bool), 11)
    assert st["n_runs_min"] == 19
    assert st["band"] == pytest.approx(list(chi2_band(11, 19)), abs=1e-12)
    assert st["inside"] and st["frac_steps_inside_band"] > 0.85
    assert st["per_step"][300] == pytest.approx(np.mean(np.delete(v[:, 300], 3)))


def test_detections_figure_over_image(tmp_path, small):
    import cv2
    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    img = np.zeros((scn.camera.resolution_px[1], scn.camera.resolution_px[0]), np.uint16)
    (tmp_path / "images" / "left").mkdir(parents=True)
    for k in (0, 1):
        assert cv2.imwrite(str(tmp_path / "images" / "left" / f"{k:06d}.png"), img + 1000 * k)
    build_report(tmp_path)
    assert (tmp_path / "figures" / "detections.png").stat().st_size > 10_000
    assert "figures/detections.png" in (tmp_path / "report.md").read_text()


def test_simulated_triad_sigma_of_stated_setup(tmp_path, small):
    """The paper's stated camera gives single-frame TRIAD σ well above its 0.27/0.11/0.26°."""
    scn, truth = small
    make_fake_run(tmp_path, scn, truth)
    sig = np.array(predicted_triad_sigma_deg(tmp_path, scn, np.random.default_rng(3),
                                             n_frames=60, n_draws=10))
    # 600 samples per axis: the sample σ is within ~6 % (1σ) of the true one
    assert np.all((sig > 0.35) & (sig < 1.2)), sig
    assert np.mean(sig) > 2.0 * np.mean([0.27, 0.11, 0.26])


def test_lighting_summary_without_matched_shadowed_corners():
    """A comparison whose one side has no matched corner says so instead of a blank error."""
    from pipeline.report import _lighting_summary
    light = {"lit": {"match_rate": 0.27, "pixel_err_rms_px": 0.54},
             "self_shadow": {"match_rate": 0.0, "pixel_err_rms_px": None}}
    (line,) = _lighting_summary(light, None)
    assert line == ("Self-shadow: a visible corner the sun does not reach (in a sunlit frame) "
                    "is matched 0.0 % of the time against 27.0 % for lit corners (too few "
                    "matched to compare their pixel error).")
    assert _lighting_summary({}, None) == []


def test_an_error_axis_is_cut_only_where_a_bound_dwarfs_the_errors(tmp_path):
    from matplotlib.image import imread
    from pipeline.plots import _error_figure, _error_limits
    t = np.linspace(0.0, 100.0, 1001)
    err = 0.5 * np.sin(t / 7.0)
    sig = np.full_like(t, 0.3)
    every = np.ones(len(t), bool)
    top, cut = _error_limits([err], [sig], every)
    assert not cut and top == pytest.approx(1.15 * 0.9)          # the whole bound: 3σ = 0.9
    spike = sig.copy()
    spike[400:450] = 8.0                                           # a sparse phase's consider term
    top, cut = _error_limits([err], [spike], every)
    assert cut and top == pytest.approx(1.15 * 0.9)               # the bound's median, not 24
    top, cut = _error_limits([err], [spike], t > 50.0)             # a window after the spike
    assert not cut and top == pytest.approx(1.15 * 0.9)
    top, cut = _error_limits([3 * err], [spike], every)            # errors above the median bound
    assert cut and top == pytest.approx(1.15 * 1.5, rel=1e-4)
    e3, s3 = np.column_stack([err] * 3), np.column_stack([spike] * 3)
    path = _error_figure(tmp_path / "f.png", t, [("UKF", e3, s3, "C0")], "deg", "δθ", "test",
                         (50.0, 100.0))
    assert imread(path).shape[0] > 500


def test_the_rigid_fit_gets_its_figure_where_a_run_has_one(tmp_path, small):
    from pipeline.io import read_csv, write_csv
    from pipeline.plots import RIGID_FIGURE
    scn, truth = small

    def with_rigid_fit(run_dir):                   # the rigid fit measured what TRIAD did
        est = read_csv(run_dir / "estimates.csv")
        for a in "wxyz":
            est[f"rigid_q_{a}"] = est[f"triad_q_{a}"]
        write_csv(run_dir / "estimates.csv", list(est), np.column_stack(list(est.values())))

    make_fake_run(tmp_path / "syn", scn, truth)
    with_rigid_fit(tmp_path / "syn")
    build_report(tmp_path / "syn")
    assert not (tmp_path / "syn" / "figures" / RIGID_FIGURE).exists()   # the filters took TRIAD
    _fake_rendered(tmp_path / "ren", scn, truth)
    with_rigid_fit(tmp_path / "ren")
    text = build_report(tmp_path / "ren").read_text()
    assert (tmp_path / "ren" / "figures" / RIGID_FIGURE).stat().st_size > 10_000
    assert f"figures/{RIGID_FIGURE}" in text


def test_a_determination_axis_is_cut_about_the_median_only_for_outlier_frames():
    from pipeline.plots import _determination_limits
    rng = np.random.default_rng(5)
    biased = 0.5 + 0.05 * rng.standard_normal(1000)
    assert _determination_limits(biased) is None                 # a bias is no outlier
    assert _determination_limits(np.full(50, 0.3)) is None       # nor a constant
    spiky = biased.copy()
    spiky[[100, 600]] = [40.0, -90.0]                              # two frames with 3 points
    lo, hi, n_out = _determination_limits(spiky)
    assert n_out == 2
    assert lo < biased.min() and hi > biased.max()               # the bulk stays in view
    assert hi - lo < 30.0


def test_windows_the_run_does_not_cover_are_said_and_clipped(tmp_path, small):
    """A 60 s run judged on the paper's 50–300 s and 200–250 s windows: the figures say
    what part they are of, the report's header and acceptance rows name it, and the
    warnings say which window is cut short or empty."""
    scn, truth = small
    scn = scn.with_overrides(**{"evaluation.rotation_window_s": [50.0, 300.0],
                                "evaluation.inertia_window_s": [200.0, 250.0]})
    make_fake_run(tmp_path, scn, truth)
    text = build_report(tmp_path).read_text()
    m = json.loads((tmp_path / "metrics.json").read_text())
    t_end = float(truth.t[-1])
    assert m["rotation"]["ukf"]["window_s"] == [50.0, t_end]
    assert m["rotation"]["ukf"]["inertia_window_s"] is None
    assert m["translation"]["window_s"] == [5.0, t_end]
    w = m["warnings"]
    assert any("evaluation.rotation_window_s is 50–300 s" in x and f"50–{t_end:g} s only" in x
               for x in w), w
    assert any("ends before evaluation.inertia_window_s (200–250 s)" in x for x in w), w
    assert not any("convergence_s" in x for x in w)
    assert f"rotation 50–300 s (here 50–{t_end:g} s)" in text
    assert "inertia 200–250 s (no sample in it)" in text
    assert f"| UKF attitude error, max over 50–{t_end:g} s [deg] |" in text
    assert "| UKF inertia ratios vs truth, max (no sample in its window) [-] | ≤ 0.02 | — |" in text
    assert "## Warnings" in text
    # the paper table's rows over the rotation window say which part of it they are of
    assert f"| UKF attitude error max (this run over 50–{t_end:g} s) [deg] |" in text
    assert f"| EKF rate error max (this run over 50–{t_end:g} s) [deg/s] |" in text
    assert f"Here the EKF/UKF max-error ratio (over 50–{t_end:g} s) is " in text
    # Table 3 and the inertia figures' captions say there is no estimate to show
    assert ("No EKF or UKF estimate: the run has no sample in the inertia window "
            f"(200–250 s); it ends at {t_end:g} s.") in text
    assert "- **Table 3.**" not in text
    assert "their error over the whole run (no sample in the 200–250 s Table 3 window)" in text
    assert "their error over the Table 3 window" not in text


def test_a_window_with_no_sample_has_no_consistency_band(tmp_path, small):
    """A run that ends before the rotation window: the EKF's and UKF's NEES/NIS rows say
    "—" for the band and the verdict, not a band of NaNs."""
    scn, truth = small
    scn = scn.with_overrides(**{"evaluation.rotation_window_s": [200.0, 300.0]})
    make_fake_run(tmp_path, scn, truth)
    text = build_report(tmp_path).read_text()
    assert "nan" not in text.split("## Consistency")[1].split("\n## ")[0]
    for f in ("EKF", "UKF"):
        for q, dof in (("NEES", 11), ("NIS", 3)):
            assert f"| {f} (δθ, δω, δI) | {q} | {dof} | — | — | — |" in text, (f, q)
    assert "| KF (ρ, ρ̇, b) | NEES | 9 |" in text
    assert "| KF (ρ, ρ̇, b) | NEES | 9 | — |" not in text


@pytest.mark.parametrize("duration_s", [10.0, 20.0, 60.0])
def test_a_convergence_is_judged_only_as_far_as_the_run_goes(tmp_path, duration_s):
    """"converged by 20 s": a run at least that long that is not within its limits at its
    end fails; a shorter one cannot tell, and says so.  One that is within them to its end
    passes, a shorter one only as far as it goes.  A 10 s run whose rotation window is the
    whole run names that window in the paper table's rotation rows."""
    from pipeline.io import read_json
    from pipeline.report import write_report
    scn = small_scenario().with_overrides(**{
        "run.duration_s": duration_s, "evaluation.rotation_window_s": [5.0, duration_s],
        "evaluation.inertia_window_s": [5.0, duration_s]})
    make_fake_run(tmp_path, scn, simulate_truth(scn))
    build_report(tmp_path)
    m = read_json(tmp_path / "metrics.json")
    conv = m["translation"]["converged_s"]
    assert conv is not None and conv <= 20.0                  # the fake run converges ...
    text = (tmp_path / "report.md").read_text()
    verdict = "pass" if duration_s >= 20.0 else f"pass (held to {duration_s:g} s only)"
    assert f"| translation converged by 20 s [s] | ≤ 20 | {conv:g} | {verdict} |" in text
    assert f"| UKF attitude error max (this run over 5–{duration_s:g} s) [deg] |" in text
    m["translation"]["converged_s"] = None                    # ... this one does not
    text = write_report(tmp_path, metrics=m).read_text()
    verdict = "FAIL" if duration_s >= 20.0 else "— (the run ends first)"
    assert (f"| translation converged by 20 s [s] | ≤ 20 | not by {duration_s:g} s | "
            f"{verdict} |") in text
    assert f"| translation converged [s] | 20 | not by {duration_s:g} s | — |" in text


@pytest.mark.parametrize("rendered_pairs", [0, 3])
def test_the_timing_of_a_run_on_images_already_on_disk_gives_no_render_times(
        tmp_path, small, rendered_pairs):
    """Every image on disk (a resumed run, or `run --images`): no render time, kernel count
    or per-pair render figure to give, and the report says why; a run that rendered some
    pairs lists them."""
    from pipeline.io import read_json
    from pipeline.report import write_report
    scn, truth = small
    _fake_rendered(tmp_path, scn, truth)
    build_report(tmp_path)
    m = read_json(tmp_path / "metrics.json")
    m["timing"] = {"wall_s": 9.0, "render_s": 4.0 * rendered_pairs, "front_end_s": 2.0,
                   "frames_rendered": rendered_pairs, "first_pair_s": 5.0,
                   "s_per_stereo_pair": 4.0, "jit_misses_after_first_frame": 0}
    text = write_report(tmp_path, metrics=m).read_text()
    timing = text.split("## Timing")[1].split("\n## ")[0]
    assert "| stereo pairs rendered by this run |" in timing and "`front_end_s`" in timing
    for key in ("render_s", "first_pair_s", "s_per_stereo_pair",
                "jit_misses_after_first_frame"):
        assert (f"`{key}`" in timing) is bool(rendered_pairs), key
    assert ("No pair was rendered by this run" in timing) is (not rendered_pairs)


def test_filters_that_never_started_are_said(tmp_path, small):
    from pipeline.io import read_csv, write_csv
    scn, truth = small
    make_fake_run(tmp_path, scn, truth)
    build_report(tmp_path)
    assert not any("never started" in x for x in
                   json.loads((tmp_path / "metrics.json").read_text()).get("warnings", []))
    est = read_csv(tmp_path / "estimates.csv")
    for k in est:
        if k.startswith(("ekf_", "ukf_")):
            est[k] = np.full_like(est[k], np.nan)
    write_csv(tmp_path / "estimates.csv", list(est), np.column_stack(list(est.values())))
    text = build_report(tmp_path).read_text()
    w = json.loads((tmp_path / "metrics.json").read_text())["warnings"]
    said = [x for x in w if "the EKF and the UKF never started" in x]
    assert len(said) == 1 and f"no attitude estimate in {len(truth)} frames" in said[0]
    assert said[0] in text
    assert "a longer run" in said[0] and "is the target in the images" not in said[0]
    # the window has samples, the filters none: Table 3 says so, not that the run is short
    assert ("No EKF or UKF estimate over the inertia window (30–50 s): the filters did not "
            "run through it") in text
    assert "no sample in the inertia window" not in text
    est["n_features"] = np.zeros_like(est["n_features"])      # the cameras saw nothing
    write_csv(tmp_path / "estimates.csv", list(est), np.column_stack(list(est.values())))
    build_report(tmp_path)
    w = json.loads((tmp_path / "metrics.json").read_text())["warnings"]
    said = [x for x in w if "never started" in x]
    assert len(said) == 1 and "no frame held 3 features: is the target in the images?" in said[0]


def test_the_explanations_follow_the_run(tmp_path, small):
    """The re-framing TRIAD went through is the feature map's, and the R1 paragraph is the
    paper's constant only when the run used it."""
    scn, truth = small
    make_fake_run(tmp_path / "a", scn, truth)
    fm = json.loads((tmp_path / "a" / "feature_map.json").read_text())
    (tmp_path / "a" / "feature_map.json").write_text(json.dumps(
        {**fm, "reframes": [{"t": 15.0, "ids": [5, 2, 3]}]}))
    text = build_report(tmp_path / "a").read_text()
    assert "(TRIAD after 15 s on the chained frame of points 5, 2, 3)" in text
    assert "4, 2, 3" not in text
    assert "The paper's R1 =" in text and "Not the paper's constant R1" not in text
    prop = scn.with_overrides(**{"estimation.measurement_noise": "propagated"})
    make_fake_run(tmp_path / "b", prop, truth)
    text = build_report(tmp_path / "b").read_text()
    assert "Not the paper's constant R1" in text and "The paper's R1 =" not in text
    assert "chained frame" not in text


def test_consistency_section_states_each_window_and_the_empty_filters():
    from pipeline.report import consistency_section
    stat = {"average": 9.5, "band": [4.86, 14.4], "dof": 9, "frac_steps_inside_band": 0.8}
    none = {"average": None, "band": [6.35, 16.91], "dof": 11, "frac_steps_inside_band": None}
    c = {"n_runs": 3, "measurement_noise": "paper", "initial_estimate": "drawn",
         "filters": {"kf": {"nees": stat, "nis": {**stat, "dof": 3}, "window_s": [20.0, 30.0]},
                     "ukf": {"nees": none, "nis": {**none, "dof": 3}, "window_s": None}}}
    text = consistency_section(c)
    assert "| KF | NEES | 9 | 20–30 | 9.5 | 4.86 – 14.40 | 0.8 | consistent |" in text
    assert "| UKF | NEES | 11 | — | — |" in text
    assert "UKF: no estimate inside its window" in text


def test_a_window_of_one_sample_is_no_window_and_filters_without_truth_ran(tmp_path, small):
    """Convergence at the run's last sample: no translation window (not a maximum over one
    sample), said as a window the run does not reach.  A run whose truth frame cannot be
    rebuilt has no attitude errors, but its filters ran: no "never started"."""
    scn, truth = small
    t_end = float(truth.t[-1])
    make_fake_run(tmp_path / "a", scn.with_overrides(**{"evaluation.convergence_s": t_end}),
                  truth)
    build_report(tmp_path / "a")
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert m["translation"]["window_s"] is None and m["translation"]["com_err_mm"] is None
    assert any("evaluation.convergence_s" in w and "or at its first sample" in w
               for w in m["warnings"])
    make_fake_run(tmp_path / "b", scn, truth)
    fm = json.loads((tmp_path / "b" / "feature_map.json").read_text())
    (tmp_path / "b" / "feature_map.json").write_text(json.dumps({**fm, "frame_ids": [1, 2]}))
    build_report(tmp_path / "b")
    w = json.loads((tmp_path / "b" / "metrics.json").read_text())["warnings"]
    assert any("no feature frame" in x for x in w) and not any("never started" in x for x in w)


def test_compare_to_a_run_whose_scenario_does_not_read_still_reports(tmp_path, small):
    scn, truth = small
    make_fake_run(tmp_path / "a", scn, truth)
    make_fake_run(tmp_path / "old", scn, truth)
    build_report(tmp_path / "old")
    with open(tmp_path / "old" / "scenario.toml", "a") as f:
        f.write("\n[legacy]\nfoo = 1\n")
    text = build_report(tmp_path / "a", compare_to=tmp_path / "old").read_text()
    assert "`old`'s scenario.toml does not read here" in text
    assert "old (synthetic)" in text
