"""Bad input and reused directories at the command line: one message naming the file, key
or option, exit code 2 (1 for a failed seed), no traceback, and no earlier run's files left
beside a new run's."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from pipeline.cli import main

SHORT = ["--duration", "0.3"]
# evaluation windows inside SHORT's 0.3 s (no warning that the run ends before them)
FITTING_WINDOWS = ["--set", "evaluation.convergence_s=0.1",
                   "--set", "evaluation.rotation_window_s=[0.1,0.3]",
                   "--set", "evaluation.inertia_window_s=[0.1,0.3]"]


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def bad(res, *words):
    """Exit code 2, every word in the message, no traceback."""
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    for w in words:
        assert w in res.output, (w, res.output)


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "syn"
    res = invoke("run", *SHORT, "-q", "--out", out)
    assert res.exit_code == 0, res.output
    return out


def copy_run(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("args, key", [
    (["--seed", "-1"], "run.seed"),
    (["--duration", "inf"], "run.duration_s"),
    (["--duration", "1e12"], "at most 1e+07"),
    (["--set", "run.camera_rate_hz=inf"], "run.camera_rate_hz")])
def test_bad_run_values_are_one_error_and_write_nothing(tmp_path, args, key):
    for cmd in ("run", "render"):
        res = invoke(cmd, *args, "--out", tmp_path / cmd)
        bad(res, key)
        assert not (tmp_path / cmd).exists()


def test_a_binary_config_or_sweep_is_named(tmp_path):
    blob = tmp_path / "image.png"
    blob.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    bad(invoke("run", "--config", blob, "--out", tmp_path / "o"), str(blob), "UTF-8")
    bad(invoke("batch", blob, "--out", tmp_path / "b"), str(blob), "UTF-8")
    assert not (tmp_path / "o").exists() and not (tmp_path / "b").exists()


def test_a_sweep_naming_a_missing_base_scenario_names_its_key(tmp_path):
    sweep = tmp_path / "s.toml"
    sweep.write_text('config = "nope.toml"\n')
    bad(invoke("batch", sweep, "--out", tmp_path / "b"), "key 'config'", "nope.toml",
        "relative to the sweep file")


def test_an_out_path_under_a_file_is_one_error(tmp_path):
    (tmp_path / "afile").write_text("x")
    for cmd in ("run", "render"):
        bad(invoke(cmd, *SHORT, "--out", tmp_path / "afile" / "sub"), "afile")
    assert (tmp_path / "afile").read_text() == "x"


def test_an_empty_path_is_refused_not_taken_for_the_current_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sweep.toml").write_text('config = "x.toml"\n')
    for args in (("run", *SHORT, "--out", ""), ("render", *SHORT, "--out", ""),
                 ("montecarlo", "--seeds", "1", *SHORT, "--out", ""),
                 ("batch", "sweep.toml", "--out", ""), ("report", ""),
                 ("run", "--config", "", *SHORT), ("bench", "--out", "")):
        bad(invoke(*args), "is empty")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.toml"]


def test_a_non_run_directory_is_refused_untouched(tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("keep")
    for cmd in ("run", "render"):
        res = invoke(cmd, *SHORT, "--out", d)
        bad(res, str(d), "not a satpose run directory")
        assert "ends before" not in res.output           # one error, no warning before it
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt"]


def test_a_users_scenario_file_does_not_make_a_run_directory(tmp_path):
    """A directory where a user keeps a scenario as scenario.toml beside their own figures
    is not one satpose wrote (no meta.satpose_version): refused, nothing removed."""
    import shutil
    from scenes.config import PAPER_SCENARIO
    d = tmp_path / "proj"
    (d / "figures").mkdir(parents=True)
    (d / "figures" / "fig1.png").write_bytes(b"png")
    (d / "report.md").write_text("mine")
    shutil.copy(PAPER_SCENARIO, d / "scenario.toml")
    bad(invoke("run", "--config", d / "scenario.toml", *SHORT, "--no-report", "--out", d),
        "not a satpose run directory")
    assert (d / "figures" / "fig1.png").is_file() and (d / "report.md").read_text() == "mine"


def test_another_writers_temporary_does_not_make_a_directory_foreign(tmp_path):
    """A shard that started a moment earlier leaves only its atomic write's temporary:
    the directory still counts as new."""
    from pipeline.run import check_render_dir, prepare_run_dir
    d = tmp_path / "o"
    d.mkdir()
    (d / ".scenario.toml.k2j3.tmp.toml").write_text("")
    check_render_dir(d)
    prepare_run_dir(d)
    (d / "stray.txt").write_text("x")
    with pytest.raises(Exception, match="not a satpose run directory"):
        prepare_run_dir(d)
    with pytest.raises(Exception, match="exists and is not a directory"):
        prepare_run_dir(d / "stray.txt")


def _killed_writers_temporary(directory, name):
    """The temporary that a process killed inside ``atomic_path`` leaves (it ends with
    os._exit, as under SIGKILL: no cleanup runs)."""
    import subprocess
    import sys
    code = ("import os, sys; from pipeline.io import atomic_path\n"
            "with atomic_path(sys.argv[1]) as tmp:\n"
            "    tmp.write_text('half')\n"
            "    os._exit(9)\n")
    subprocess.run([sys.executable, "-c", code, str(directory / name)], check=False)
    left = list(directory.glob(f".{name}.*"))
    assert len(left) == 1 and left[0].read_text() == "half", left
    assert not (directory / name).is_file() or (directory / name).read_text() != "half"
    return left[0]


def test_a_rerun_removes_what_a_killed_run_left_and_keeps_live_writers_temporaries(tmp_path):
    """A run killed while writing leaves its temporary; the next run into the directory
    removes it and says so.  A live process's temporary (another shard writing now) and
    another host's (a shared disk) stay."""
    from pipeline.io import atomic_path, stale_temporaries
    out = tmp_path / "o"
    assert invoke("run", *SHORT, "-q", "--no-report", "--out", out).exit_code == 0
    dead = _killed_writers_temporary(out, "estimates.csv")
    (out / "figures").mkdir(exist_ok=True)
    dead_fig = _killed_writers_temporary(out / "figures", "a.png")
    other_host = out / ".truth.csv.00000000p1.abcdefgh.tmp.csv"
    other_host.write_text("")
    with atomic_path(out / "b.txt") as live:           # this process: alive
        assert stale_temporaries(out) == sorted([dead, dead_fig])
        res = invoke("run", *SHORT, "--no-report", "--out", out)
        assert res.exit_code == 0, res.output
        assert "removed 2 temporaries that a killed run left" in res.output
        assert not dead.exists() and not dead_fig.exists()
        assert live.exists() and other_host.exists()
        live.write_text("x")
    assert (out / "b.txt").read_text() == "x"
    res = invoke("run", *SHORT, "--no-report", "--out", out)
    assert res.exit_code == 0 and "removed" not in res.output, res.output


def test_a_temporary_that_cannot_be_removed_is_left_and_the_run_goes_on(tmp_path, monkeypatch):
    """A write-protected directory or another user's file: the rerun leaves that temporary
    (it is hidden and harms no run) rather than stop on it; so does a file gone meanwhile."""
    import pathlib
    out = tmp_path / "o"
    assert invoke("run", *SHORT, "-q", "--no-report", "--out", out).exit_code == 0
    kept = _killed_writers_temporary(out, "truth.csv")
    gone = _killed_writers_temporary(out, "estimates.csv")
    unlink = pathlib.Path.unlink

    def refuse(self, missing_ok=False):
        if self.name == kept.name:
            raise PermissionError(1, "Operation not permitted", str(self))
        if self.name == gone.name:                 # another rerun took it first
            unlink(self)
            raise FileNotFoundError(2, "No such file or directory", str(self))
        return unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(pathlib.Path, "unlink", refuse)
    res = invoke("run", *SHORT, "--no-report", "--out", out)
    assert res.exit_code == 0, res.output
    assert kept.exists() and not gone.exists() and "removed" not in res.output


def test_render_batch_and_monte_carlo_remove_what_a_killed_run_left(tmp_path, monkeypatch):
    import pipeline.render_run as render_run
    from scenes.config import PAPER_SCENARIO
    d = tmp_path / "r"
    d.mkdir()
    t = _killed_writers_temporary(d, "camera.json")

    def stop(*a, **k):                     # the sweep is done before the first render
        raise KeyboardInterrupt

    monkeypatch.setattr(render_run, "render_sequence", stop)
    res = invoke("render", *SHORT, "--out", d)
    assert res.exit_code == 130, res.output
    assert f"{d}: removed 1 temporary that a killed run left (e.g. {t.name})" in res.output
    assert not t.exists()
    b = tmp_path / "b"
    b.mkdir()
    t = _killed_writers_temporary(b, "summary.csv")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'config = "{PAPER_SCENARIO}"\nmode = "synthetic"\n'
                     f'[set]\n"run.duration_s" = 0.3\n[[case]]\nname = "one"\n')
    res = invoke("batch", sweep, "-q", "--out", b)
    assert res.exit_code == 0 and "removed 1 temporary" in res.output, res.output
    assert not t.exists() and (b / "summary.csv").is_file()
    mc = tmp_path / "mc"
    mc.mkdir()
    t = _killed_writers_temporary(mc, "consistency.json")
    res = invoke("montecarlo", "--seeds", "1", "--duration", "0.3", "--out", mc)
    assert res.exit_code == 0, res.output
    assert "removed 1 temporary" in res.output and not t.exists()


def test_rendering_into_a_finished_rendered_run_is_refused(tmp_path):
    from pipeline.run import check_render_dir, resolve, write_scenario
    from scenes.config import PAPER_SCENARIO, ScenarioError, load_scenario
    d = tmp_path / "rr"
    d.mkdir()
    write_scenario(resolve(load_scenario(PAPER_SCENARIO), "rendered"), d)
    check_render_dir(d)                         # images only so far: rendering resumes
    (d / "estimates.csv").write_text("t\n0\n")
    with pytest.raises(ScenarioError, match="holds a finished run"):
        check_render_dir(d)


def test_a_rerun_leaves_none_of_the_earlier_runs_products(synthetic_run, tmp_path):
    """A run into a run directory, without a report, leaves no earlier metrics, report or
    figures beside its own estimates (they would describe another run)."""
    d = copy_run(synthetic_run, tmp_path / "again")
    (d / "front_end.json").write_text("{}")              # as a rendered run leaves it
    assert (d / "metrics.json").is_file() and (d / "figures").is_dir()
    res = invoke("run", *SHORT, "--seed", "5", "--no-report", "-q", "--out", d)
    assert res.exit_code == 0, res.output
    for name in ("metrics.json", "report.md", "figures", "front_end.json"):
        assert not (d / name).exists(), name
    assert (d / "estimates.csv").is_file() and "seed = 5" in (d / "scenario.toml").read_text()


def test_the_mode_is_the_scenarios_not_the_labels(synthetic_run, tmp_path):
    """A synthetic run in a directory that still holds a render's labels is evaluated
    as synthetic (meta.mode), not as a rendered run with those labels."""
    from pipeline.evaluate import load_run
    d = copy_run(synthetic_run, tmp_path / "lab")
    (d / "labels.json").write_text(json.dumps({"frames": []}))
    assert load_run(d).mode == "synthetic"


def test_rendering_into_a_synthetic_run_is_refused(synthetic_run, tmp_path):
    d = copy_run(synthetic_run, tmp_path / "syn")
    before = (d / "truth.csv").read_bytes()
    bad(invoke("render", *SHORT, "--out", d), "holds a synthetic run")
    assert (d / "truth.csv").read_bytes() == before and not (d / "images").exists()


def _cut(path, keep):
    data = path.read_bytes()
    path.write_bytes(data[:keep if keep >= 0 else len(data) + keep])


@pytest.mark.parametrize("name, keep, words", [
    ("estimates.csv", -40, ["estimates.csv", "unreadable", "columns"]),
    ("estimates.csv", 0, ["estimates.csv", "empty file"]),
    ("truth.csv", -40, ["truth.csv", "unreadable"]),
    ("feature_map.json", 30, ["feature_map.json", "not JSON"]),
    ("covariances.npz", 100, ["covariances.npz", "not an .npz"])])
def test_a_cut_short_run_file_is_named_by_report(synthetic_run, tmp_path, name, keep, words):
    d = copy_run(synthetic_run, tmp_path / "cut")
    _cut(d / name, keep)
    bad(invoke("report", d), *words)


def test_report_on_a_run_that_did_not_finish_says_how_to_run_it_again(synthetic_run, tmp_path):
    """A run cut off before its estimates (scenario.toml written, estimates.csv not) is
    named as such, with the command that runs it again, not taken for a stranger's
    directory; the command given does finish it."""
    d = copy_run(synthetic_run, tmp_path / "cut")
    (d / "estimates.csv").unlink()
    res = invoke("report", d)
    bad(res, "missing estimates.csv", "did not finish",
        f"'satpose run --mode synthetic --config {d / 'scenario.toml'} --out {d}'")
    assert "is this a satpose run directory" not in res.output
    assert invoke("run", "--mode", "synthetic", "--config", d / "scenario.toml", "-q",
                  "--out", d).exit_code == 0
    assert invoke("report", d).exit_code == 0


@pytest.fixture(scope="module")
def rendered_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "ren"
    res = invoke("run", "--mode", "rendered", "--duration", "0.2", "--set",
                 "render.resolution_px=[96,96]", "-q", "--no-report", "--out", out)
    assert res.exit_code == 0, res.output
    return out


@pytest.mark.render
@pytest.mark.parametrize("name, keep, words", [
    ("camera.json", 100, ["camera.json", "not JSON"]),
    ("front_end.json", 1, ["front_end.json", "not JSON"]),
    ("glints.npz", 100, ["glints.npz", "not an .npz"])])
def test_a_cut_short_rendered_run_file_is_named_by_report(rendered_run, tmp_path, name, keep,
                                                          words):
    d = copy_run(rendered_run, tmp_path / "cut")
    _cut(d / name, keep)
    bad(invoke("report", d), *words)


@pytest.mark.render
def test_a_rendered_run_without_its_labels_is_reported_with_a_warning(rendered_run, tmp_path):
    d = copy_run(rendered_run, tmp_path / "nolabels")
    (d / "labels.json").unlink()
    res = invoke("report", d)
    assert res.exit_code == 0, res.output
    assert "warning: labels.json missing: the front-end figures" in res.output
    assert "front_end" not in json.loads((d / "metrics.json").read_text())


@pytest.mark.render
def test_report_on_a_render_alone_says_how_to_estimate_from_it(rendered_run, tmp_path):
    d = copy_run(rendered_run, tmp_path / "render_only")
    for name in ("estimates.csv", "covariances.npz", "feature_map.json"):
        (d / name).unlink()
    bad(invoke("report", d), "missing estimates.csv", "it holds a render",
        f"--config {d / 'scenario.toml'} --out {d}")


@pytest.mark.render
def test_a_rendered_run_takes_its_front_end_settings_from_the_scenario(rendered_run, tmp_path,
                                                                       monkeypatch):
    """--set frontend.* reaches the FrontEnd the rendered run builds, the run's
    scenario.toml records it and its report says so (on the fixture's images, --images)."""
    import pipeline.rendered as rendered
    seen = []

    class Recording(rendered.FrontEnd):
        def __init__(self, camera, config=None, rng=None):
            seen.append(config)
            super().__init__(camera, config, rng=rng)
    monkeypatch.setattr(rendered, "FrontEnd", Recording)
    out = tmp_path / "fe"
    res = invoke("run", "--mode", "rendered", "--duration", "0.2", "--set",
                 "render.resolution_px=[96,96]", "--set", "frontend.ransac_iterations=61",
                 "--set", "frontend.edge_agree_px=0.125", "--images", rendered_run, "-q",
                 "--no-report", "--out", out)
    assert res.exit_code == 0, res.output
    assert [(c.ransac_iterations, c.edge_agree_px) for c in seen] == [(61, 0.125)]
    assert "edge_agree_px = 0.125" in (out / "scenario.toml").read_text()
    assert invoke("report", out).exit_code == 0
    assert ("Front end: edge_agree_px = 0.125, ransac_iterations = 61 (the rest its "
            "defaults)") in (out / "report.md").read_text()


REN = ["--mode", "rendered", "--set", "render.resolution_px=[96,96]"]


def _files(d):
    """Every file under d -> its bytes."""
    return {p.relative_to(d): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.render
def test_a_run_on_another_directorys_images_leaves_them_untouched_and_estimates_the_same(
        rendered_run, tmp_path):
    """--images: the front end and the estimators run on the images of a rendered
    directory, nothing is written there, the run directory links to them, and the
    measurements and estimates are those of the run made in that directory; a shorter
    --duration takes the first frames, and a rerun in the run directory keeps the link."""
    src = copy_run(rendered_run, tmp_path / "src")
    before = _files(src)
    out = tmp_path / "out"
    res = invoke("run", *REN, "--duration", "0.2", "--images", src, "--no-report", "-q",
                 "--out", out)
    assert res.exit_code == 0, res.output
    assert _files(src) == before
    assert (out / "images").is_symlink()
    assert (out / "images").resolve() == (src / "images").resolve()
    for name in ("measurements.csv", "estimates.csv", "labels.json", "camera.json"):
        assert (out / name).read_bytes() == (src / name).read_bytes(), name
    again = invoke("run", *REN, "--duration", "0.1", "--no-report", "-q", "--out", out)
    assert again.exit_code == 0, again.output
    assert (out / "images").is_symlink() and _files(src) == before
    rows = (src / "measurements.csv").read_text().splitlines()
    frame = rows[0].split(",").index("frame")
    first = [r for r in rows[1:] if float(r.split(",")[frame]) <= 1]
    assert (out / "measurements.csv").read_text().splitlines()[1:] == first


@pytest.mark.render
def test_a_run_on_another_directorys_images_is_refused_where_it_cannot_be_right(
        rendered_run, tmp_path):
    """--images is refused, with nothing written, for a synthetic run, frames the
    directory does not hold (naming the first and the --duration it covers), another
    scenario's images (naming the key), the run's own --out, a directory satpose did not
    render into, and an --out with images of its own; and a render into a run directory
    whose images are another's is refused."""
    src = rendered_run
    out = tmp_path / "out"
    bad(invoke("run", "--duration", "0.2", "--images", src, "--out", out),
        "--images", "only with --mode rendered")
    bad(invoke("run", *REN, "--duration", "0.5", "--images", src, "--out", out),
        "frame 3 (t = 0.3 s) is not rendered there", "--duration 0.2",
        f"satpose run --mode rendered --config {src / 'scenario.toml'} --duration 0.5 "
        f"--out {src}")                         # (src holds a finished run: not `render`)
    bad(invoke("run", *REN, "--duration", "0.2", "--set", "render.spp=4", "--images", src,
               "--out", out), "holds images of another scenario", "render.spp")
    bad(invoke("run", *REN, "--duration", "0.2", "--images", src, "--out", src),
        f"the run's --out {src} is that directory")
    bad(invoke("run", *REN, "--duration", "0.2", "--images", src, "--out", src / "sub"),
        "is inside it, and a run on its images writes nothing there")
    (tmp_path / "plain").mkdir()
    bad(invoke("run", *REN, "--duration", "0.2", "--images", tmp_path / "plain", "--out", out),
        "not a directory satpose rendered into")
    assert not out.exists()
    own = copy_run(rendered_run, tmp_path / "own")
    bad(invoke("run", *REN, "--duration", "0.2", "--images", src, "--out", own),
        f"{own} holds images of its own")
    res = invoke("run", *REN, "--duration", "0.2", "--images", src, "--no-report", "-q",
                 "--out", out)
    assert res.exit_code == 0, res.output
    bad(invoke("render", "--duration", "0.2", "--set", "render.resolution_px=[96,96]",
               "--out", out), "its images are those of", f"satpose render --out {src}")
    bad(invoke("run", *REN, "--duration", "0.5", "--out", out),
        f"{out}/images links to", "frame 3 (t = 0.3 s)")
    bad(invoke("run", *REN, "--duration", "0.2", "--images", tmp_path / "gone", "--out", out),
        "no such directory")
    bad(invoke("run", *REN, "--duration", "0.2", "--images", out, "--out", tmp_path / "o2"),
        f"its images are those of {src.resolve()}; give that directory instead")
    moved = copy_run(rendered_run, tmp_path / "moved")
    link = tmp_path / "linked"
    assert invoke("run", *REN, "--duration", "0.2", "--images", moved, "--no-report", "-q",
                  "--out", link).exit_code == 0
    moved.rename(tmp_path / "elsewhere")
    bad(invoke("run", *REN, "--duration", "0.2", "--out", link), "no such directory",
        "--images DIR: where it is now")
    res = invoke("report", link)             # the run's own files still make its report
    assert res.exit_code == 0, res.output
    assert f"images/ links to {moved.resolve() / 'images'}, which is not there" in res.output


@pytest.mark.render
def test_images_kept_elsewhere_by_hand_still_render_there_and_a_link_can_be_repointed(
        rendered_run, tmp_path):
    """A run directory whose images/ is a link made by hand (the images kept on another
    disk) is not taken for an --images run: it resumes and renders into the link as
    before.  A run made with --images can be pointed at another render of the same
    scenario."""
    hand = copy_run(rendered_run, tmp_path / "hand")
    store = tmp_path / "store"
    store.mkdir()
    (hand / "images").rename(store / "hand_images")
    (hand / "images").symlink_to(store / "hand_images", target_is_directory=True)
    res = invoke("run", *REN, "--duration", "0.3", "--no-report", "-q", "--out", hand)
    assert res.exit_code == 0, res.output
    assert (store / "hand_images/left/000003.png").is_file()
    spp4 = tmp_path / "spp4"
    assert invoke("render", "--duration", "0.2", "--set", "render.resolution_px=[96,96]",
                  "--set", "render.spp=4", "-q", "--out", spp4).exit_code == 0
    out = tmp_path / "out"
    assert invoke("run", *REN, "--duration", "0.2", "--images", rendered_run, "--no-report",
                  "-q", "--out", out).exit_code == 0
    res = invoke("run", *REN, "--duration", "0.2", "--set", "render.spp=4", "--images", spp4,
                 "--no-report", "-q", "--out", out)
    assert res.exit_code == 0, res.output
    assert (out / "images").resolve() == (spp4 / "images").resolve()


@pytest.mark.render
def test_a_frame_gone_from_the_linked_images_mid_run_is_an_error_not_a_render(
        rendered_run, tmp_path, monkeypatch):
    """The run on another directory's images never renders: a frame removed there after
    the checks is one error, and nothing is drawn into that directory."""
    import pipeline.run as run_mod
    src = copy_run(rendered_run, tmp_path / "src")
    link = run_mod.link_images

    def link_then_lose_a_frame(s, run_dir):
        link(s, run_dir)
        (src / "images/left/000002.png").unlink()
    monkeypatch.setattr(run_mod, "link_images", link_then_lose_a_frame)
    bad(invoke("run", *REN, "--duration", "0.2", "--images", src, "--no-report", "-q",
               "--out", tmp_path / "out"), "frame 2", "is gone since the run began")
    assert not (src / "images/left/000002.png").exists()


REN256 = ["--mode", "rendered", "--duration", "2.5", "--set", "render.resolution_px=[256,256]"]


@pytest.fixture(scope="module")
def run_256(tmp_path_factory):
    """A rendered run with attitude estimates: 26 frames at 256² (the rotational filters
    start at frame 15)."""
    out = tmp_path_factory.mktemp("cli") / "r256"
    res = invoke("run", *REN256, "-q", "--no-report", "--out", out)
    assert res.exit_code == 0, res.output
    return out


@pytest.mark.render
def test_a_rendered_run_records_its_rigid_fits_and_the_evaluation_finds_a_turned_map(
        run_256, tmp_path):
    """map_fits.npz holds every frame's rigid fit (the frames with a rigid attitude in
    estimates.csv) under the measurement rows' own ids.  The evaluation's map frame turn
    (frame.map_frame_turn) gives back a turn D put into a copy's map coordinates from
    frame 18 on, exactly (D ∘ the turn before), and nothing before it; with the rotation
    window over the run, the metrics, the report's sentence and the figure are written;
    a run with another attitude method leaves no map_fits.npz behind."""
    import shutil
    import numpy as np
    from scipy.spatial.transform import Rotation
    from pipeline.evaluate import evaluate_run, map_frame_turn, run_series, running_nanmedian
    from pipeline.io import read_csv, read_npz
    f = read_npz(run_256 / "map_fits.npz")
    meas = read_csv(run_256 / "measurements.csv")
    rows = set(zip(meas["frame"].astype(int).tolist(), meas["id"].astype(int).tolist()))
    assert all((int(k), int(i)) in rows for k, i in zip(f["frame"], f["id"]))
    est = read_csv(run_256 / "estimates.csv")
    assert set(f["frame"].tolist()) == set(np.flatnonzero(np.isfinite(est["rigid_q_w"])))
    run, s, _ = run_series(run_256)
    before = map_frame_turn(run, s)
    assert np.isfinite(before[18:]).all() and np.nanmax(np.degrees(np.abs(before))) < 5.0
    turned = tmp_path / "turned"
    shutil.copytree(run_256, turned, symlinks=True)
    D = Rotation.from_rotvec(np.radians([0.4, -0.3, 0.5]))
    X = f["X_feat0_m"].copy()
    late = f["frame"] >= 18
    X[late] = D.apply(X[late])
    np.savez(turned / "map_fits.npz", **{**f, "X_feat0_m": X})
    run2, s2, _ = run_series(turned)
    after = map_frame_turn(run2, s2)
    np.testing.assert_array_equal(after[:18], before[:18])
    want = (D * Rotation.from_rotvec(before[18:])).as_rotvec()
    np.testing.assert_allclose(after[18:], want, atol=1e-9)
    res = invoke("run", *REN256, "--measurements", run_256, "-q", "--out", tmp_path / "w",
                 "--set", "evaluation.rotation_window_s=[1.0,2.5]")
    assert res.exit_code == 0, res.output
    mt = json.loads((tmp_path / "w" / "metrics.json").read_text())["frame"]["map_frame_turn"]
    assert mt["n_frames"] > 5
    slow = running_nanmedian(before, s.t, mt["smooth_s"])
    e = s.rot["ukf"]["att_err"]
    k = (s.t >= 1.0) & np.isfinite(slow).all(axis=1) & np.isfinite(e).all(axis=1)
    np.testing.assert_allclose(mt["ukf_beyond_turn_rms_deg"],
                               np.degrees(np.sqrt(np.mean((e[k] - slow[k]) ** 2, axis=0))))
    assert mt["n_frames"] == ((s.t >= 1.0) & np.isfinite(slow).all(axis=1)).sum() > k.sum()
    assert "the map frame each rigid fit measured in turned" in (
        tmp_path / "w" / "report.md").read_text()
    assert (tmp_path / "w" / "figures" / "map_frame_turn.png").exists()
    quest = tmp_path / "w"
    res = invoke("run", *REN256, "--measurements", run_256, "-q", "--no-report", "--out", quest,
                 "--set", "estimation.attitude_method_rendered=quest")
    assert res.exit_code == 0, res.output
    assert not (quest / "map_fits.npz").exists()
    assert evaluate_run(quest)["frame"]["map_frame_turn"] is None


@pytest.mark.render
def test_a_run_on_another_runs_measurements_runs_no_front_end_and_estimates_the_same(
        run_256, tmp_path, monkeypatch):
    """--measurements: no image is rendered or read by a front end, nothing is written in
    the other run's directory, and with the same settings the estimates are that run's to
    the byte (measurements.csv reads back as the same doubles); another [estimation]
    setting estimates anew; the report says whose measurements they were."""
    import pipeline.rendered as rendered
    import pipeline.render_run as render_run

    def no(*a, **k):
        raise AssertionError("the front end or the renderer ran")
    monkeypatch.setattr(rendered, "FrontEnd", no)
    monkeypatch.setattr(render_run, "TargetRenderer", no)
    before = _files(run_256)
    out = tmp_path / "same"
    res = invoke("run", *REN256, "--measurements", run_256, "-q", "--out", out)
    assert res.exit_code == 0, res.output
    assert _files(run_256) == before
    for name in ("measurements.csv", "estimates.csv", "covariances.npz", "feature_map.json",
                 "map_fits.npz", "front_end.json", "labels.json", "camera.json", "glints.npz"):
        assert (out / name).read_bytes() == (run_256 / name).read_bytes(), name
    assert (out / "images").resolve() == (run_256 / "images").resolve()
    assert f"measurements_from = \"{run_256}\"" in (out / "scenario.toml").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["front_end"]["measurements_from"] == str(run_256)
    assert f"are those of `{run_256}`" in (out / "report.md").read_text()
    assert metrics["timing"]["front_end_s"] is None      # it did not run: no time of its own
    est = (run_256 / "estimates.csv").read_text().splitlines()
    q = est[0].split(",").index("ukf_q_w")
    assert sum(r.split(",")[q] != "nan" for r in est[1:]) >= 5          # the UKF ran
    paper = tmp_path / "paper_noise"
    res = invoke("run", *REN256, "--set", "estimation.measurement_noise_rendered=paper",
                 "--measurements", out, "-q", "--no-report", "--out", paper)
    assert res.exit_code == 0, res.output
    assert (paper / "measurements.csv").read_bytes() == (run_256 / "measurements.csv"
                                                         ).read_bytes()
    assert (paper / "estimates.csv").read_text() != "\n".join(est) + "\n"
    # cut off before its estimates: report gives the command that runs it again, on the
    # same measurements, and that command does
    (paper / "estimates.csv").unlink()
    again = (f"'satpose run --mode rendered --config {paper / 'scenario.toml'} "
             f"--measurements {out} --out {paper}'")
    bad(invoke("report", paper), "did not finish", again)
    assert invoke("run", "--mode", "rendered", "--config", paper / "scenario.toml",
                  "--measurements", out, "-q", "--no-report", "--out", paper).exit_code == 0
    assert (paper / "estimates.csv").is_file()


@pytest.mark.render
def test_a_run_on_another_runs_measurements_is_refused_where_they_are_not_its_own(
        rendered_run, synthetic_run, tmp_path):
    """--measurements is refused, with nothing written, for a synthetic run, beside
    --images, for another front-end setting, seed or duration (naming the key), a synthetic
    run's or an unfinished render's directory, the other run's own directory or one inside
    it, and an --out with images of its own; a measurements.csv of another run's frames is
    named by file and line."""
    src = rendered_run
    out = tmp_path / "out"
    bad(invoke("run", "--duration", "0.2", "--measurements", src, "--out", out),
        "--measurements", "only with --mode rendered")
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", src, "--images", src,
               "--out", out), "give one of them")
    for more, key in ((["--set", "frontend.ransac_iterations=61"], "frontend"),
                      (["--seed", "3"], "run.seed"), (["--duration", "0.1"], "run.duration_s"),
                      (["--set", "render.spp=4"], "render.spp")):
        args = ["--duration", "0.2"] + more if more[0] != "--duration" else more
        res = invoke("run", *REN, *args, "--measurements", src, "--out", out)
        bad(res, "holds the measurements of another scenario", key,
            "only [estimation] and [evaluation] may differ")
        assert ("drop --duration" in res.output) == (key == "run.duration_s"), res.output
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", synthetic_run, "--out",
               out), "not a rendered run's directory", "a synthetic run")
    render_only = tmp_path / "render_only"
    assert invoke("render", "--duration", "0.2", "--set", "render.resolution_px=[96,96]",
                  "-q", "--out", render_only).exit_code == 0
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", render_only, "--out", out),
        "not a rendered run's directory")
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", src, "--out", src),
        f"the run's --out {src} is that directory")
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", src, "--out", src / "s"),
        "is inside it")
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", tmp_path / "gone",
               "--out", out), "no such directory")
    own = copy_run(rendered_run, tmp_path / "own")
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", src, "--out", own),
        f"{own} holds images of its own")
    assert not out.exists()
    other = copy_run(rendered_run, tmp_path / "other")
    rows = (other / "measurements.csv").read_text().splitlines()
    frame = rows[0].split(",").index("frame")
    if len(rows) > 1:
        f = rows[1].split(",")
        f[frame] = "7"
        rows[1] = ",".join(f)
    else:
        rows.append(",".join(["0.1", "7"] + ["1"] * (len(rows[0].split(",")) - 2)))
    (other / "measurements.csv").write_text("\n".join(rows) + "\n")
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", other, "--out", out),
        f"{other / 'measurements.csv'}: line 2 (frame 7", "no frame of this run's 3")
    (other / "measurements.csv").write_text("t,frame,id\n")
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", other, "--out", out),
        f"{other / 'measurements.csv'} has not the columns of measurements.csv")
    assert not out.exists()


@pytest.mark.render
def test_a_run_on_another_runs_measurements_leaves_no_stale_file_and_says_whose_front_end(
        rendered_run, run_256, tmp_path, monkeypatch):
    """A run on another's measurements, into an --out an --images run wrote, keeps none of
    that run's files the other lacks (glints.npz); a run from its scenario.toml without
    --measurements does not claim them; an --out whose images are a link made by hand is
    refused; and a front end other than this one (a setting's default, its code, or no
    record in front_end.json) is warned of, naming the setting."""
    src = copy_run(rendered_run, tmp_path / "src")
    (src / "glints.npz").unlink()
    out = tmp_path / "out"
    assert invoke("run", *REN, "--duration", "0.2", "--images", rendered_run, "--no-report",
                  "-q", "--out", out).exit_code == 0
    assert (out / "glints.npz").is_file()
    monkeypatch.chdir(tmp_path)                  # a relative DIR is recorded as absolute
    res = invoke("run", *REN, "--duration", "0.2", "--measurements", "src", "-q", "--out", out)
    assert res.exit_code == 0, res.output
    assert not (out / "glints.npz").exists()
    assert json.loads((out / "metrics.json").read_text())["front_end"][
        "measurements_from"] == str(src.absolute())
    again = tmp_path / "again"
    res = invoke("run", "--mode", "rendered", "--config", out / "scenario.toml", "--images",
                 rendered_run, "-q", "--out", again)
    assert res.exit_code == 0, res.output
    assert "measurements_from" not in json.loads((again / "metrics.json").read_text()
                                                 )["front_end"]
    assert "The front end did not run" not in (again / "report.md").read_text()
    hand = copy_run(rendered_run, tmp_path / "hand")     # its images kept on another disk
    (hand / "images").rename(tmp_path / "store")
    (hand / "images").symlink_to(tmp_path / "store", target_is_directory=True)
    bad(invoke("run", *REN, "--duration", "0.2", "--measurements", src, "--out", hand),
        "holds images of its own (a directory, or a link made by hand)")
    assert (hand / "images").resolve() == (tmp_path / "store").resolve()
    twice = tmp_path / "twice"                   # on those: its link is its own, a rerun runs
    for _ in range(2):
        res = invoke("run", *REN, "--duration", "0.2", "--measurements", hand, "-q",
                     "--no-report", "--out", twice)
        assert res.exit_code == 0, res.output
    assert (twice / "images").resolve() == (tmp_path / "store").resolve()
    other = copy_run(run_256, tmp_path / "r256")
    fe = json.loads((other / "front_end.json").read_text())
    res = invoke("run", *REN256, "--measurements", other, "-q", "--out", tmp_path / "m0")
    assert res.exit_code == 0 and "measurements of" not in res.output, res.output
    assert "by this front end (settings, code and libraries)" in (tmp_path / "m0" / "report.md"
                                                                  ).read_text()
    for change, words in ((lambda d: d["config"].update(ransac_iterations=7),
                           ["made with frontend.ransac_iterations = 7", "a default changed"]),
                          (lambda d: d.update(code_sha256="0" * 64),
                           ["another version of the code that makes them"]),
                          (lambda d: d["libraries"].update(opencv="1.0"),
                           ["other libraries (opencv 1.0 there"]),
                          (lambda d: d.pop("config"), ["does not record the front end"]),
                          (lambda d: d.clear(), ["does not record the front end"])):
        d = json.loads(json.dumps(fe))
        change(d)
        (other / "front_end.json").write_text(json.dumps(d) if d else "null")
        res = invoke("run", *REN256, "--measurements", other, "-q", "--out", tmp_path / "m")
        assert res.exit_code == 0, res.output
        for w in words:
            assert w in res.output, (w, res.output)
            assert w in (tmp_path / "m" / "report.md").read_text().replace("\n", " ")


def test_a_cut_short_metrics_file_to_compare_to_is_named(synthetic_run, tmp_path):
    other = copy_run(synthetic_run, tmp_path / "other")
    assert invoke("report", other).exit_code == 0
    _cut(other / "metrics.json", 1)
    bad(invoke("report", synthetic_run, "--compare-to", other), "metrics.json", "not JSON")


def test_a_csv_whose_rows_miss_a_column_is_named(tmp_path):
    from pipeline.io import RunFileError, read_csv
    p = tmp_path / "x.csv"
    p.write_text("t,a,b\n0,1\n1,2\n")
    with pytest.raises(RunFileError, match="2 columns under a header of 3"):
        read_csv(p)
    p.write_text("t\n0.5\n")                   # one column, one row: a table of one
    assert read_csv(p)["t"].tolist() == [0.5]
    # the line as an editor counts it, whichever way the row is bad
    p.write_text("t,a\n0,1\n1,2\n2,3\n3,x\n")
    with pytest.raises(RunFileError, match="line 5, column 2: 'x' is not a number"):
        read_csv(p)
    p.write_text("t,a\n0,1\n1,2\n2\n3,4\n")
    with pytest.raises(RunFileError, match="line 4: 1 column under a header of 2"):
        read_csv(p)
    p.write_bytes(b"t,a\n" + b"0,1\n" * 5000 + b"1,\xff\n")   # past numpy's first block
    with pytest.raises(RunFileError, match="line 5002: not UTF-8 text"):
        read_csv(p)


def test_a_corrupt_image_is_named_with_the_fix(tmp_path):
    from pipeline.io import RunFileError
    from pipeline.sensor import read_png
    p = tmp_path / "000003.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n cut")
    with pytest.raises(RunFileError, match="000003.png: cannot read the image.*render again"):
        read_png(p, 12)


def test_estimates_cut_at_a_line_boundary_are_named(synthetic_run, tmp_path):
    d = copy_run(synthetic_run, tmp_path / "short")
    lines = (d / "estimates.csv").read_text().splitlines(keepends=True)
    (d / "estimates.csv").write_text("".join(lines[:-1]))          # the last frame lost
    bad(invoke("report", d), "estimates.csv", "ends at 0.2 s", "truth.csv at 0.3 s")


def test_truth_cut_at_a_line_boundary_is_named(synthetic_run, tmp_path):
    d = copy_run(synthetic_run, tmp_path / "short")
    for name in ("truth.csv", "estimates.csv"):
        lines = (d / name).read_text().splitlines(keepends=True)
        (d / name).write_text("".join(lines[:-1]))              # the last frame lost in both
    bad(invoke("report", d), "truth.csv", "3 rows", "the scenario's 4 frames", "cut short")


def test_an_edited_feature_map_is_named(synthetic_run, tmp_path):
    d = copy_run(synthetic_run, tmp_path / "fmap")
    (d / "feature_map.json").write_text("{}")
    bad(invoke("report", d), "feature_map.json", "'frame_ids'", "Re-run")


@pytest.mark.render
@pytest.mark.parametrize("text, words", [
    ('{"frames": 5}', ["not labels as satpose writes them", "writes it again"]),
    ("[]", ["no labels for 3 of the run's 3 frames", "writes it again"]),
    (None, ["no labels for 1 of the run's 3 frames (the first: frame 2)"])])
def test_edited_labels_are_named_with_the_fix(rendered_run, tmp_path, text, words):
    d = copy_run(rendered_run, tmp_path / "lab")
    if text is None:                                 # the last frame's labels dropped
        data = json.loads((d / "labels.json").read_text())
        data["frames"] = data["frames"][:-1]
        text = json.dumps(data)
    (d / "labels.json").write_text(text)
    bad(invoke("report", d), "labels.json", *words)


def test_a_header_only_estimates_file_is_named(synthetic_run, tmp_path):
    d = copy_run(synthetic_run, tmp_path / "hdr")
    head = (d / "estimates.csv").read_text().splitlines()[0]
    (d / "estimates.csv").write_text(head + "\n")
    bad(invoke("report", d), "estimates.csv", "no rows")


def test_bench_checks_its_out_file_before_measuring(tmp_path):
    (tmp_path / "afile").write_text("x")
    bad(invoke("bench", "--out", tmp_path / "afile" / "b.json"), "--out", "not a directory")


def test_montecarlo_and_batch_refuse_a_run_directory_and_a_foreign_one(synthetic_run,
                                                                       tmp_path):
    from scenes.config import PAPER_SCENARIO
    d = copy_run(synthetic_run, tmp_path / "run")
    before = sorted(p.name for p in d.iterdir())
    sweep = tmp_path / "sw.toml"
    sweep.write_text(f'config = "{PAPER_SCENARIO}"\nmode = "synthetic"\n[set]\n'
                     f'"run.duration_s" = 0.3\n[grid]\n"run.seed" = [1]\n')
    bad(invoke("montecarlo", "--seeds", "1", *SHORT, "--out", d), str(d), "holds one run")
    bad(invoke("batch", sweep, "--out", d), str(d), "holds one run")
    assert sorted(p.name for p in d.iterdir()) == before
    f = tmp_path / "foreign"
    f.mkdir()
    (f / "important.txt").write_text("data")
    bad(invoke("montecarlo", "--seeds", "1", *SHORT, "--out", f), "important.txt")
    bad(invoke("batch", sweep, "--out", f), "important.txt")
    assert [p.name for p in f.iterdir()] == ["important.txt"]
    own = tmp_path / "own"                     # a sweep kept beside its results is no stranger
    own.mkdir()
    (own / "sw.toml").write_text(sweep.read_text())
    res = invoke("batch", own / "sw.toml", "-q", "--out", own)
    assert res.exit_code == 0 and (own / "summary.md").is_file(), res.output


def test_montecarlo_reports_a_failed_seed_with_exit_code_1(tmp_path, monkeypatch):
    """One seed's run raises: the others are averaged, stderr names the failure, exit 1."""
    import pipeline.run as run_mod
    real = run_mod.run_scenario

    def flaky(scn, *a, **k):
        if scn.run.seed == 4:
            raise FloatingPointError("P not positive definite at step 3")
        return real(scn, *a, **k)

    monkeypatch.setattr(run_mod, "run_scenario", flaky)
    res = invoke("montecarlo", "--seeds", "2", "--first-seed", "3", *SHORT,
                 "--out", tmp_path / "mc")
    assert res.exit_code == 1, res.output
    assert "1 of 2 runs failed" in res.output and "seed 4" in res.output
    assert "Traceback" not in res.output
    got = json.loads((tmp_path / "mc" / "consistency.json").read_text())
    assert got["seeds"] == [3] and got["failed_runs"][0]["seed"] == 4


def test_montecarlo_keeps_the_initial_estimate_a_set_gives(tmp_path):
    res = invoke("montecarlo", "--seeds", "1", *SHORT, "--set",
                 "montecarlo.initial_estimate=paper", *FITTING_WINDOWS, "-q",
                 "--out", tmp_path / "mc")
    assert res.exit_code == 0, res.output
    assert res.output.strip() == str(tmp_path / "mc" / "consistency.md")   # -q: the path
    got = json.loads((tmp_path / "mc" / "consistency.json").read_text())
    assert got["initial_estimate"] == "paper"
    bad(invoke("montecarlo", "--first-seed", "-1", "--out", tmp_path / "m2"), "--first-seed")


def test_a_set_value_that_is_not_toml_is_named():
    bad(invoke("run", "--set", "render.resolution_px=[64,64", "--out", "/nonexistent/x"),
        "--set", "not valid TOML")
    bad(invoke("run", "--set", "run=3", "--out", "/nonexistent/x"), "override 'run'",
        "a table of keys")


def test_an_option_and_a_set_that_disagree_are_one_error(tmp_path):
    for args, words in ((["--duration", "0.3", "--set", "run.duration_s=5"],
                         ("--duration 0.3", "run.duration_s=5")),
                        (["--seed", "3", "--set", "run={seed = 4}"], ("--seed 3", "run.seed=4"))):
        for cmd in ("run", "render"):
            bad(invoke(cmd, *args, "--out", tmp_path / cmd), *words, "disagree")
            assert not (tmp_path / cmd).exists()
    bad(invoke("montecarlo", "--initial", "paper", "--set", "montecarlo.initial_estimate=drawn",
               "--out", tmp_path / "mc"), "--initial paper", "disagree")
    bad(invoke("montecarlo", "--set", "run.seed=5", "--out", tmp_path / "mc"), "--first-seed")
    assert not (tmp_path / "mc").exists()
    res = invoke("run", "--duration", "0.3", "--set", "run.duration_s=0.3", "-q", "--no-report",
                 "--out", tmp_path / "same")
    assert res.exit_code == 0, res.output
    assert "duration_s = 0.3" in (tmp_path / "same" / "scenario.toml").read_text()


def test_an_interrupt_is_exit_code_130_without_a_traceback(tmp_path, monkeypatch):
    import pipeline.run as run_mod

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_mod, "run_scenario", interrupted)
    res = invoke("run", *SHORT, "--out", tmp_path / "o")
    assert res.exit_code == 130 and "interrupted" in res.output, res.output
    assert "Traceback" not in res.output


def test_sigterm_is_exit_code_143_and_says_the_command_resumes(tmp_path, monkeypatch):
    import os
    import signal

    import pipeline.run as run_mod

    def terminated(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)        # what a scheduler's kill sends

    old = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(run_mod, "run_scenario", terminated)
    try:
        res = invoke("run", *SHORT, "--out", tmp_path / "o")
    finally:
        signal.signal(signal.SIGTERM, old)
    assert res.exit_code == 143 and "terminated; the same command resumes" in res.output
    assert "Traceback" not in res.output


def test_a_read_only_directory_or_a_full_disk_names_the_file_meant(tmp_path, monkeypatch):
    import errno
    import pathlib

    import pipeline.io as io

    def read_only(*a, dir=None, **k):          # mkstemp names its own temporary
        raise OSError(errno.EROFS, "Read-only file system", f"{dir}/.scenario.toml.x.tmp")

    monkeypatch.setattr(io.tempfile, "mkstemp", read_only)
    bad(invoke("run", *SHORT, "-q", "--out", tmp_path / "ro"),
        f"{tmp_path / 'ro' / 'scenario.toml'}: Read-only file system")
    monkeypatch.undo()

    def full(self, *a, **k):                   # a write to a full disk names no file
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pathlib.Path, "write_text", full)
    res = invoke("run", *SHORT, "-q", "--out", tmp_path / "full")
    monkeypatch.undo()
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert f"{tmp_path / 'full' / 'scenario.toml'}: No space left on device" in res.output
    assert not list((tmp_path / "full").glob(".*tmp*"))       # no temporary left behind


def test_a_run_that_ends_before_the_evaluation_windows_says_so(tmp_path):
    res = invoke("run", *SHORT, "--no-report", "--out", tmp_path / "short")
    assert res.exit_code == 0, res.output
    assert ("run.duration_s = 0.3 s ends before evaluation.convergence_s from 20 s, "
            "evaluation.rotation_window_s from 50 s, evaluation.inertia_window_s from 200 s"
            in res.output)
    res = invoke("run", "--duration", "1", "--set", "evaluation.convergence_s=0.5",
                 "--set", "evaluation.rotation_window_s=[0.5,1]", "--set",
                 "evaluation.inertia_window_s=[0.5,1]", "--no-report", "--out", tmp_path / "ok")
    assert res.exit_code == 0 and "ends before" not in res.output, res.output


def test_metrics_and_timing_give_one_wall_time_and_the_report_its_own(synthetic_run):
    t = json.loads((synthetic_run / "timing.json").read_text())
    m = json.loads((synthetic_run / "metrics.json").read_text())["timing"]
    assert m["wall_s"] == t["wall_s"] and t["report_s"] > 0


@pytest.mark.render
def test_a_rendered_run_without_its_measurements_is_refused_with_the_fix(rendered_run,
                                                                          tmp_path):
    d = copy_run(rendered_run, tmp_path / "nomeas")
    (d / "measurements.csv").unlink()
    bad(invoke("report", d), "missing measurements.csv",
        f"satpose run --mode rendered --out {d}")


def test_a_group_directory_keeps_long_seed_names_hidden_files_and_names_a_bad_scenario(
        tmp_path):
    from pipeline.montecarlo import SEED_DIR
    from pipeline.run import UNREADABLE, check_group_dir, scenario_difference
    from scenes.config import PAPER_SCENARIO, load_scenario
    d = tmp_path / "mc"
    (d / "seed_1000000").mkdir(parents=True)              # f"seed_{seed:06d}" past 6 digits
    (d / ".DS_Store").write_text("")                      # a file browser's, no stranger
    check_group_dir(d, "Monte Carlo", lambda p: p.is_dir() and SEED_DIR.fullmatch(p.name))
    (d / "seed_1000000" / "scenario.toml").write_text("[run")
    assert scenario_difference(d / "seed_1000000", load_scenario(PAPER_SCENARIO)) == UNREADABLE


def test_a_run_replacing_another_scenarios_run_says_what_differs(synthetic_run, tmp_path):
    d = copy_run(synthetic_run, tmp_path / "again")
    res = invoke("run", *SHORT, "--seed", "9", "--no-report", "--out", d)
    assert res.exit_code == 0, res.output
    assert f"{d}: replacing the run there, of another scenario (run.seed = 2014 there, 9 here)" \
        in res.output
    res = invoke("run", *SHORT, "--seed", "9", "--no-report", "--out", d)   # the same: silent
    assert res.exit_code == 0 and "replacing the run" not in res.output, res.output


def test_report_compare_to_reads_the_other_run_and_says_how_it_differs(synthetic_run, tmp_path):
    other = tmp_path / "other"
    res = invoke("run", "--duration", "0.5", "--no-report", "-q", "--out", other)
    assert res.exit_code == 0, res.output
    before = sorted(p.name for p in other.iterdir())
    mine = copy_run(synthetic_run, tmp_path / "mine")
    res = invoke("report", mine, "--compare-to", other)
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in other.iterdir()) == before       # nothing written there
    text = (mine / "report.md").read_text()
    assert "other (synthetic)" in text
    assert "`other` differs from this run's scenario in run.duration_s = 0.5 there, 0.3 here" \
        in text


@pytest.mark.parametrize("how, sig", [("chained", "SIGINT"), ("unchained", "SIGINT"),
                                      ("swallowed", "SIGINT"), ("swallowed", "SIGTERM")])
def test_a_signal_whose_exception_is_wrapped_or_swallowed_still_stops_the_command(
        tmp_path, monkeypatch, how, sig):
    """drjit turns a KeyboardInterrupt raised inside mi.render into a RuntimeError (with or
    without the cause); a finaliser prints and drops one.  The command goes by the signal
    it got: 130 for SIGINT, 143 for SIGTERM, one message, no traceback."""
    import signal

    import pipeline.run as run_mod
    sig = getattr(signal, sig)

    def hit(*a, **k):
        if how == "unchained":                   # no cause, no context: only the record
            _swallow(sig)
            raise RuntimeError("drjit.custom: error")
        try:
            _swallow(sig, reraise=True)
        except KeyboardInterrupt as exc:
            raise RuntimeError("drjit.custom(<mitsuba.python.util._RenderOp>): error "
                               "while performing a custom differentiable operation") from exc

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    monkeypatch.setattr(run_mod, "run_scenario",
                        hit if how != "swallowed" else lambda *a, **k: _swallow(sig))
    signal.signal(signal.SIGINT, signal.default_int_handler)   # as a shell starts it
    try:
        res = invoke("run", *SHORT, "--out", tmp_path / "o")
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    want = 143 if sig == signal.SIGTERM else 130
    assert res.exit_code == want, res.output
    assert "the same command resumes" in res.output and "Traceback" not in res.output


def _swallow(sig, reraise=False):
    import os
    try:
        os.kill(os.getpid(), sig)
        for _ in range(1000):                     # the handler runs between bytecodes
            pass
    except KeyboardInterrupt:
        if reraise:
            raise
        # dropped, as a finaliser's "Exception ignored" does
    return {"wall_s": 0.0}


def test_montecarlo_names_an_out_path_it_cannot_make_before_running(tmp_path):
    (tmp_path / "afile").write_text("x")
    res = invoke("montecarlo", "--seeds", "2", *SHORT, "-q", "--out", tmp_path / "afile" / "m")
    bad(res, "afile", "Not a directory")
    assert "runs failed" not in res.output


def test_a_cut_short_scenario_file_is_named_as_such(synthetic_run, tmp_path):
    """run: the directory is named with its cut-short scenario.toml, not as another's;
    batch: such a case is named for removal before anything runs, not failed forever."""
    from scenes.config import PAPER_SCENARIO
    d = copy_run(synthetic_run, tmp_path / "run")
    _cut(d / "scenario.toml", 300)
    bad(invoke("run", *SHORT, "-q", "--out", d), str(d), "scenario.toml does not read",
        "remove that directory")
    sweep = tmp_path / "sw.toml"
    sweep.write_text(f'config = "{PAPER_SCENARIO}"\nmode = "synthetic"\n[set]\n'
                     f'"run.duration_s" = 0.3\n[grid]\n"run.seed" = [1, 2]\n')
    res = invoke("batch", sweep, "-q", "--out", tmp_path / "b")
    assert res.exit_code == 0, res.output
    _cut(tmp_path / "b" / "case-001" / "scenario.toml", 300)
    res = invoke("batch", sweep, "-q", "--out", tmp_path / "b")
    bad(res, "case-001", "scenario.toml does not read", "remove that directory",
        "runs case case-001 again")


@pytest.mark.parametrize("name", ["estimates.csv", "truth.csv"])
def test_batch_runs_again_a_case_whose_run_file_was_cut_short(tmp_path, name):
    from scenes.config import PAPER_SCENARIO
    sweep = tmp_path / "sw.toml"
    sweep.write_text(f'config = "{PAPER_SCENARIO}"\nmode = "synthetic"\n[set]\n'
                     f'"run.duration_s" = 0.3\n[grid]\n"run.seed" = [1, 2]\n')
    out = tmp_path / "b"
    assert invoke("batch", sweep, "-q", "--out", out).exit_code == 0
    whole = (out / "case-001" / name).read_bytes()
    (out / "case-001" / name).write_bytes(whole[:100])
    res = invoke("batch", sweep, "-q", "--out", out)
    assert res.exit_code == 0, res.output
    assert (out / "case-001" / name).read_bytes() == whole          # run again, as it was


def test_meta_keys_and_a_key_in_both_set_and_grid_are_refused(tmp_path):
    from scenes.config import PAPER_SCENARIO
    bad(invoke("run", *SHORT, "--set", "meta.mode=rendered", "--out", tmp_path / "r"),
        "--set meta.mode", "--mode")
    assert not (tmp_path / "r").exists()
    for body, words in [('[set]\n"meta.mode" = "rendered"\n', ["[set] key 'meta.mode'"]),
                        ('[[case]]\nname = "a"\n"meta.source" = "x"\n',
                         ["[[case]] #1 key 'meta.source'"]),
                        ('[set]\n"run.seed" = 3\n[grid]\n"run.seed" = [1, 2]\n',
                         ["key 'run.seed'", "in [set] and in [grid]"])]:
        sweep = tmp_path / "sw.toml"
        sweep.write_text(f'config = "{PAPER_SCENARIO}"\n' + body)
        bad(invoke("batch", sweep, "--out", tmp_path / "b"), "sw.toml", *words)
        assert not (tmp_path / "b").exists()


def test_an_orbit_inside_the_earth_is_refused_naming_the_key_and_the_overrides(tmp_path):
    """a_km is the semi-major axis, not the altitude: 600 km is a slip, not an orbit."""
    for key in ("orbit.target.a_km", "orbit.chaser.a_km"):
        res = invoke("run", *SHORT, "--set", f"{key}=600", "--out", tmp_path / "o")
        bad(res, key.rsplit(".", 1)[0], "inside the Earth", "semi-major axis",
            "with --duration / --set")
        assert "top level" not in res.output
    assert not (tmp_path / "o").exists()


def test_a_chaser_that_never_sees_the_target_is_refused_with_nothing_written(tmp_path):
    """The chaser ahead of the target (the sign of mean_anomaly_deg slipped) looks away from
    it: synthetic mode finds no frame to define Σf,0, and says so before writing."""
    res = invoke("run", *SHORT, "--set", "orbit.chaser.mean_anomaly_deg=8.5e-5",
                 "--out", tmp_path / "syn")
    bad(res, "no frame of the run sees", "off its optical axis", "orbit.chaser")
    assert not (tmp_path / "syn").exists()


@pytest.mark.render
def test_a_render_of_a_target_behind_the_cameras_is_refused_before_rendering(tmp_path):
    for args in (("run", "--mode", "rendered"), ("render",)):
        res = invoke(*args, *SHORT, "--set", "orbit.chaser.mean_anomaly_deg=8.5e-5",
                     "--out", tmp_path / "r")
        bad(res, "behind the cameras at every frame", "mean_anomaly_deg")
        assert not (tmp_path / "r").exists()


def test_an_estimates_column_renamed_is_one_error_and_the_old_outputs_stay(synthetic_run,
                                                                         tmp_path):
    """A column the evaluation reads is not silently NaN (with a wrong diagnosis after it)."""
    for name, col in (("estimates.csv", "ukf_q_w"), ("truth.csv", "rho_x_m")):
        d = copy_run(synthetic_run, tmp_path / name)
        before = (d / "metrics.json").read_bytes()
        path = d / name
        head, rest = path.read_text().split("\n", 1)
        path.write_text(head.replace(col, col + "_old") + "\n" + rest)
        bad(invoke("report", d), str(path), f"no column {col!r}", "edited")
        assert (d / "metrics.json").read_bytes() == before


def test_quiet_keeps_the_warnings(synthetic_run, tmp_path):
    """-q drops progress and log lines, not what the user must hear: a finished run of
    another scenario replaced, windows the run ends before."""
    d = copy_run(synthetic_run, tmp_path / "again")
    res = invoke("run", *SHORT, "--seed", "9", "-q", "--no-report", "--out", d)
    assert res.exit_code == 0, res.output
    assert "replacing the run there, of another scenario (run.seed = 2014 there, 9 here)" \
        in res.output
    assert "ends before evaluation.convergence_s" in res.output
    new = tmp_path / "new"
    res = invoke("run", *SHORT, "-q", *FITTING_WINDOWS, "--out", new)
    assert res.exit_code == 0 and res.output.strip() == str(new / "report.md"), res.output


def test_a_diverged_filter_is_said_on_stderr_without_numpys_warnings(tmp_path):
    """A pixel noise of 10⁶ px makes the rotational filters blow up: each stops (an
    overflow is a stop, as a covariance that is no longer positive definite is), the run
    still writes its report, and the command says which stopped and when."""
    res = invoke("run", "--duration", "2", "--set", "camera.pixel_noise_px=1e6", "-q",
                 "--out", tmp_path / "d")
    assert res.exit_code == 0, res.output
    said = [x for x in res.output.splitlines() if "stopped at t =" in x]
    assert any("the UKF stopped" in x for x in said), res.output
    assert all(x.startswith("satpose: warning:") for x in said)
    assert "RuntimeWarning" not in res.output
    m = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert "ukf" in m["filter_failures"]


def test_report_of_no_directory_or_of_a_run_against_itself_is_named(synthetic_run, tmp_path):
    bad(invoke("report", tmp_path / "nope"), str(tmp_path / "nope"), "no such directory")
    bad(invoke("report", synthetic_run, "--compare-to", synthetic_run), "--compare-to",
        "the run itself")


def test_montecarlo_scores_finished_seeds_again_under_other_windows(tmp_path):
    """The windows do not enter the runs: resumed with other ones, the seeds are scored
    again (not run, not refused)."""
    out = tmp_path / "mc"
    assert invoke("montecarlo", "--seeds", "1", *SHORT, "-q", "--out", out).exit_code == 0
    est = out / "seed_002014" / "estimates.csv"
    before = est.stat().st_mtime_ns
    n0 = json.loads((out / "consistency.json").read_text())["filters"]["kf"]["nees"]["n_steps"]
    res = invoke("montecarlo", "--seeds", "1", *SHORT, *FITTING_WINDOWS, "-q", "--out", out)
    assert res.exit_code == 0, res.output
    n1 = json.loads((out / "consistency.json").read_text())["filters"]["kf"]["nees"]["n_steps"]
    assert est.stat().st_mtime_ns == before and n0 == 0 and n1 > 0


def test_batch_says_when_its_cases_end_before_the_windows(tmp_path):
    from scenes.config import PAPER_SCENARIO
    sweep = tmp_path / "sw.toml"
    sweep.write_text(f'config = "{PAPER_SCENARIO}"\nmode = "synthetic"\n[set]\n'
                     f'"run.duration_s" = 0.3\n[grid]\n"run.seed" = [1, 2]\n')
    res = invoke("batch", sweep, "-q", "--out", tmp_path / "b")
    assert res.exit_code == 0, res.output
    assert "every case: run.duration_s = 0.3 s ends before evaluation.convergence_s" \
        in res.output


def test_a_failure_without_a_message_still_says_where():
    from pipeline.io import RunFileError, error_text
    from scenes.config import ScenarioError

    def empty():
        return next(iter(()))
    try:
        empty()
    except StopIteration as exc:
        text = error_text(exc)
    assert text.startswith("StopIteration (no message; raised at test_cli_errors.py:"), text
    assert error_text(RuntimeError("disk full")) == "RuntimeError: disk full"
    assert error_text(ScenarioError("f.toml: key 'x': bad")) == "f.toml: key 'x': bad"
    assert error_text(RunFileError("a.csv: cut short")) == "a.csv: cut short"


def test_a_target_too_far_to_resolve_is_warned_of_even_under_quiet(tmp_path):
    """A mean anomaly of a degree puts the chaser ~117 km behind: the run goes on (it is a
    geometry, not an error) but says the target spans a fraction of a pixel."""
    res = invoke("run", *SHORT, "--set", "orbit.chaser.mean_anomaly_deg=-1.0", "-q",
                 "--no-report", "--out", tmp_path / "far")
    assert res.exit_code == 0, res.output
    assert "the target's features span 0.16 px at t = 0" in res.output
    res = invoke("run", *SHORT, "-q", "--no-report", "--out", tmp_path / "near")
    assert res.exit_code == 0 and "span" not in res.output, res.output


def test_progress_bars_redraw_rarely_into_a_file():
    """Into a file or a pipe a bar is redrawn at most once a LOG_INTERVAL_S (a day-long
    render's log gets a line a minute): neither its updates (mininterval) nor tqdm's
    monitor thread (maxinterval, 10 s by default) draw it sooner; on a terminal it is
    tqdm's own bar."""
    import io

    from tqdm import tqdm

    from pipeline.progress import LOG_INTERVAL_S, progress_bar

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    plain = tqdm(total=5, file=io.StringIO())
    for stream, want in ((io.StringIO(), (LOG_INTERVAL_S, LOG_INTERVAL_S)),
                         (Terminal(), (plain.mininterval, plain.maxinterval))):
        bar = progress_bar(total=5, file=stream)
        assert (bar.mininterval, bar.maxinterval) == want
        bar.close()
    plain.close()
    assert LOG_INTERVAL_S >= 30 and plain.maxinterval < LOG_INTERVAL_S
    bar = progress_bar(total=5, file=io.StringIO(), mininterval=2)
    assert bar.mininterval == 2                          # a caller's own value stands
    bar.close()


def test_a_mistyped_set_key_gets_the_nearest_whole_key(tmp_path):
    """--set with a key one typo off names the key it was likely meant to be, in full."""
    for typo, meant in (("run.sed=3", "run.seed"), ("rendr.spp=4", "render.spp"),
                        ("render.sensor.exposur_s=1e-4", "render.sensor.exposure_s")):
        res = invoke("run", "--set", typo, "--out", tmp_path / "o")
        bad(res, f"override {typo.split('=')[0]!r}: no such key", f"did you mean {meant!r}?")
    res = invoke("run", "--set", "zzzz.qq=1", "--out", tmp_path / "o")
    assert res.exit_code == 2 and "did you mean" not in res.output
    assert not (tmp_path / "o").exists()
