"""Scenario loading: the paper file is accepted, every kind of bad input is rejected with
the key's path, and the CLI turns that into exit code 2 without a traceback."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner

from pipeline.cli import main
from scenes.config import PAPER_SCENARIO, ScenarioError, load_scenario, scenario_from_dict


@pytest.fixture
def raw():
    with open(PAPER_SCENARIO, "rb") as fh:
        return tomllib.load(fh)


def test_paper_values(paper):
    # Table 1, Table 2, eq. (51), section 6
    assert paper.orbit.chaser.mean_anomaly_deg == -8.5e-5
    assert paper.target.inertia[0, 1] == 3.0 and paper.target.inertia[2, 2] == 12.0
    assert paper.target.feature_positions()[6].tolist() == [0.0, -1.0, -0.5]
    assert abs(paper.camera.focal_px - 7812.5) < 1e-9
    assert paper.estimation.kf.R_diag_m2 == 4e-4 and paper.estimation.rotation.R_diag == 2e-5
    assert paper.evaluation.inertia_window_s == (200.0, 250.0)
    assert paper.run.n_steps == 3001


def _mutate(d, path, value):
    node = d
    *head, last = path
    for p in head:
        node = node[p]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value


_DELETE = object()
R = ["target", "inertia_kg_m2"]

BAD = [
    # (description, path, value, key named in the message)
    ("unknown key", ["camera", "focal_lenght_mm"], 25.0, "camera.focal_lenght_mm"),
    ("unknown section", ["rendr"], {}, "rendr"),
    ("wrong type", ["run", "seed"], "7", "run.seed"),
    ("wrong type in vector", ["target", "omega0_deg_s"], [1.0, "x", 2.0], "target.omega0_deg_s[1]"),
    ("missing value", ["camera", "focal_length_mm"], _DELETE, "camera.focal_length_mm"),
    ("non-symmetric inertia", R, [[10, 3, 2.5], [2.9, 13, 1.5], [2.5, 1.5, 12]], "target.inertia_kg_m2"),
    ("non-positive-definite inertia", R, [[1, 3, 0], [3, 1, 0], [0, 0, 1]], "target.inertia_kg_m2"),
    ("zero focal length", ["camera", "focal_length_mm"], 0.0, "camera.focal_length_mm"),
    ("negative pixel size", ["camera", "pixel_size_um"], -3.2, "camera.pixel_size_um"),
    ("zero camera rate", ["run", "camera_rate_hz"], 0.0, "run.camera_rate_hz"),
    ("negative duration", ["run", "duration_s"], -1.0, "run.duration_s"),
    ("rotation not orthonormal", ["camera", "R_cam_from_chs"], [[1, 0, 0], [0, 1, 0], [0, 0, 2]],
     "camera.R_cam_from_chs"),
]


@pytest.mark.parametrize("desc,path,value,key", BAD, ids=[b[0] for b in BAD])
def test_bad_config_names_key(raw, desc, path, value, key):
    d = copy.deepcopy(raw)
    _mutate(d, path, value)
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(d, source="bad.toml")
    assert f"key '{key}'" in str(exc.value), str(exc.value)
    assert "bad.toml" in str(exc.value)


def test_collinear_features_rejected(raw):
    d = copy.deepcopy(raw)
    d["target"]["features"] = [{"id": i, "position_m": [0.1 * i, -1.0, 0.2 * i]} for i in (1, 2, 3, 4)]
    d["estimation"].pop("initial_frame_ids"); d["estimation"].pop("reframe_ids")
    d["synthetic"]["feature_loss"] = []
    with pytest.raises(ScenarioError, match=r"key 'target.features'.*collinear"):
        scenario_from_dict(d, source="bad.toml")


def test_frame_ids_must_exist(raw):
    d = copy.deepcopy(raw)
    d["estimation"]["initial_frame_ids"] = [1, 2, 99]
    with pytest.raises(ScenarioError, match="99"):
        scenario_from_dict(d)


@pytest.mark.parametrize("desc,path,value,key", BAD[:6] + BAD[7:11], ids=[b[0] for b in BAD[:6] + BAD[7:11]])
def test_cli_exit_code_2(tmp_path, raw, desc, path, value, key):
    d = copy.deepcopy(raw)
    _mutate(d, path, value)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(tomli_w.dumps(d))
    res = CliRunner().invoke(main, ["run", "--config", str(cfg), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    assert key in res.output and "Traceback" not in res.output
    assert not (tmp_path / "o").exists()          # nothing written for a rejected scenario


def test_cli_missing_file_and_bad_toml(tmp_path):
    res = CliRunner().invoke(main, ["run", "--config", str(tmp_path / "none.toml")])
    assert res.exit_code == 2 and "not found" in res.output
    bad = tmp_path / "broken.toml"
    bad.write_text("[run\nseed = 1\n")
    res = CliRunner().invoke(main, ["run", "--config", str(bad)])
    assert res.exit_code == 2 and "not valid TOML" in res.output and "broken.toml" in res.output


def test_overrides_are_validated(paper):
    assert paper.with_overrides(**{"run.seed": 9}).run.seed == 9
    with pytest.raises(ScenarioError, match="run.duration_s"):
        paper.with_overrides(**{"run.duration_s": -5.0})
    with pytest.raises(ScenarioError, match="no such key"):
        paper.with_overrides(**{"run.sed": 1})


def test_resolved_scenario_round_trips(paper, tmp_path):
    from pipeline.run import resolve, write_scenario
    scn = resolve(paper, "synthetic", "x")
    write_scenario(scn, tmp_path)
    back = load_scenario(tmp_path / "scenario.toml")
    assert back == scn and back.meta.mode == "synthetic" and back.meta.satpose_version
    assert np.allclose(back.target.inertia, paper.target.inertia)


def test_rendered_dir_of_another_scenario_is_not_resumed(paper, tmp_path):
    """Resuming would reuse another scenario's images: refused with exit code 2."""
    from pipeline.run import resolve, write_scenario
    write_scenario(resolve(paper.with_overrides(**{"run.seed": 1}), "rendered"), tmp_path)
    (tmp_path / "images").mkdir()
    res = CliRunner().invoke(main, ["render", "--seed", "2", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "another scenario" in res.output, res.output
    assert "run.seed = 1 there, 2 here" in res.output        # names what differs


@pytest.mark.parametrize("shard, msg", [("2", "expected K/N"), ("a/b", "expected K/N"),
                                        ("0/3", "1 <= K <= N"), ("4/3", "1 <= K <= N")])
def test_bad_render_shard_is_one_error_and_writes_nothing(tmp_path, shard, msg):
    res = CliRunner().invoke(main, ["render", "--shard", shard, "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and msg in res.output and "--shard" in res.output, res.output
    assert "Traceback" not in res.output and not (tmp_path / "o").exists()


def test_render_shards_refuse_auto_exposure(tmp_path):
    res = CliRunner().invoke(main, ["render", "--shard", "1/2", "--set",
                                    "render.sensor.auto_exposure=true",
                                    "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "render.sensor.auto_exposure" in res.output, res.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, msg", [
    (["--start", "-1"], "x>=0"),
    (["--duration", "2", "--start", "3"], "0 <= start <= run.duration_s"),
    (["--start", "1", "--set", "render.sensor.auto_exposure=true"],
     "render.sensor.auto_exposure")])
def test_bad_render_start_is_one_error_and_writes_nothing(tmp_path, args, msg):
    res = CliRunner().invoke(main, ["render", *args, "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and msg in res.output and "--start" in res.output, res.output
    assert "Traceback" not in res.output and not (tmp_path / "o").exists()


def test_rendered_dir_resumes_when_only_the_estimation_changed(paper, tmp_path):
    """The images do not depend on the estimation, evaluation or Monte Carlo settings or on
    the duration: a run that changes only those reuses them (and estimates afresh); a
    render key, the frame rate or the seed still refuses."""
    from pipeline.run import check_resumable, resolve, write_scenario
    write_scenario(resolve(paper, "rendered"), tmp_path)
    (tmp_path / "images").mkdir()
    check_resumable(resolve(paper.with_overrides(**{
        "estimation.remap_after_reframe": False, "estimation.rotation.inertia_q_gain": 3.0,
        "evaluation.convergence_s": 5.0}), "rendered"), tmp_path)
    # a longer (or shorter) run: the frames at the same times are the same images
    check_resumable(resolve(paper.with_overrides(**{"run.duration_s": 600.0}), "rendered"),
                    tmp_path)
    for key, value in (("render.spp", 4), ("run.camera_rate_hz", 5.0), ("run.seed", 7)):
        with pytest.raises(ScenarioError, match="another scenario"):
            check_resumable(resolve(paper.with_overrides(**{key: value}), "rendered"),
                            tmp_path)


@pytest.mark.parametrize("over, key", [({"render.sampler": "stratified", "render.spp": 8},
                                        "spp is 8"),
                                       ({"render.sampler": "multijitter", "render.spp": 16,
                                         "render.earthshine_spp": 5}, "earthshine_spp is 5"),
                                       ({"render.sampler": "stratified", "render.spp": 16,
                                         "render.earthshine_spp": 2}, "earthshine_spp is 2"),
                                       ({"render.sampler": "stratified", "render.spp": 9},
                                        "spp // 4")])
def test_jittered_samplers_need_counts_that_fill_their_strata(paper, over, key):
    with pytest.raises(ScenarioError) as exc:
        paper.with_overrides(**over)
    assert key in str(exc.value) and "render" in str(exc.value)
    ok = paper.with_overrides(**{"render.sampler": "stratified", "render.spp": 16})
    assert ok.render.sampler == "stratified"
    for n in (2, 3, 4, 6, 8, 12, 16):          # grids Mitsuba's multijitter fills exactly
        assert paper.with_overrides(**{"render.sampler": "multijitter",
                                       "render.spp": n}).render.spp == n


def test_frontend_settings_reach_the_front_end_config(paper):
    """[frontend] keys set FrontEndConfig fields over its defaults; an integer for a float
    field is that number; none set is the defaults."""
    from pipeline.frontend.config import FrontEndConfig, front_end_config
    assert front_end_config(paper.frontend) == FrontEndConfig()
    scn = paper.with_overrides(**{"frontend.edge_agree_px": 1, "frontend.ransac_iterations": 61,
                                  "frontend.edge_refine": False})
    cfg = front_end_config(scn.frontend)
    assert cfg == FrontEndConfig(edge_agree_px=1.0, ransac_iterations=61, edge_refine=False)
    assert isinstance(cfg.edge_agree_px, float)
    # a TOML table sets its keys, not the whole table
    two = scn.with_overrides(frontend={"max_corners": 300})
    assert front_end_config(two.frontend).ransac_iterations == 61
    assert front_end_config(two.frontend).max_corners == 300
    # false turns off a setting whose None means off (TOML has no null)
    off = paper.with_overrides(**{"frontend.emit_residual_max_px": False})
    assert FrontEndConfig().emit_residual_max_px is not None
    assert front_end_config(off.frontend).emit_residual_max_px is None
    # every field but seed can be set to its default as TOML would write it (a field of a
    # type the check does not know fails here, not in a user's run)
    import dataclasses
    for f in dataclasses.fields(FrontEndConfig):
        if f.name != "seed":
            value = False if f.default is None else f.default
            assert front_end_config({f.name: value}) == FrontEndConfig(), f.name


@pytest.mark.parametrize("key, value, needle", [
    ("edge_agre_px", 0.1, "did you mean 'edge_agree_px'"),
    ("ransac_iterations", 60.5, "must be an integer"),
    ("ransac_iterations", True, "must be an integer"),
    ("edge_refine", 1, "must be true or false"),
    ("edge_agree_px", float("inf"), "must be a finite number"),
    ("edge_agree_px", True, "must be a finite number"),
    ("edge_agree_px", "abc", "must be a finite number (or false: off)"),
    ("max_corners", False, "must be an integer"),
    ("seed", 3, "run.seed"),
    ("edge_agree_px", [1.0], "must be a finite number"),
])
def test_bad_frontend_setting_names_the_key(paper, key, value, needle):
    from pipeline.frontend.config import front_end_config
    scn = paper.with_overrides(**{f"frontend.{key}": value})
    with pytest.raises(ScenarioError) as err:
        front_end_config(scn.frontend)
    assert f"frontend.{key}" in str(err.value) and needle in str(err.value)


def test_a_slide_window_too_short_for_a_drift_is_refused_while_the_test_is_on(paper):
    """frontend.slide_window below 3 frames is the key's error only while the slide rate
    is measured (slide_rate_px or emit_sigma_per_rate on; off, the window is unused); a
    negative rate or gain is refused too, also when the config is built directly."""
    from pipeline.frontend.config import FrontEndConfig, front_end_config
    with pytest.raises(ScenarioError) as err:
        front_end_config({"slide_rate_px": 0.3, "slide_window": 2})
    assert "frontend.slide_window = 2" in str(err.value) and "at least 3" in str(err.value)
    with pytest.raises(ScenarioError, match="frontend.slide_window = 1"):
        front_end_config({"emit_sigma_per_rate": 4.0, "slide_window": 1})
    with pytest.raises(ScenarioError, match="frontend.emit_sigma_per_rate = -1.0"):
        front_end_config({"emit_sigma_per_rate": -1.0})
    with pytest.raises(ValueError, match="frontend.slide_rate_px"):
        FrontEndConfig(slide_rate_px=-0.1)
    assert front_end_config({"slide_window": 2}).slide_window == 2
    assert front_end_config({"slide_rate_px": 0.3, "slide_window": 3}).slide_window == 3


@pytest.mark.parametrize("cmd", [["run", "--mode", "rendered"], ["run"], ["render"]])
def test_cli_refuses_a_bad_frontend_setting_before_writing(tmp_path, cmd):
    res = CliRunner().invoke(main, [*cmd, "--duration", "0.2", "--set",
                                    "frontend.edge_agre_px=0.1", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "frontend.edge_agre_px" in res.output, res.output
    assert "Traceback" not in res.output and not (tmp_path / "o").exists()


def test_frontend_settings_round_trip_and_keep_the_images(paper, tmp_path):
    """A run's resolved scenario.toml keeps its [frontend] table, and a rendered run that
    changes only front-end settings reuses the images (the front end runs again)."""
    from pipeline.run import check_resumable, resolve, write_scenario
    scn = resolve(paper.with_overrides(**{"frontend.edge_agree_px": 0.125}), "rendered")
    write_scenario(scn, tmp_path)
    back = load_scenario(tmp_path / "scenario.toml")
    assert back == scn and back.frontend == {"edge_agree_px": 0.125}
    (tmp_path / "images").mkdir()
    check_resumable(resolve(paper.with_overrides(**{"frontend.ransac_iterations": 61}),
                            "rendered"), tmp_path)


def test_a_synthetic_run_says_it_ignores_the_frontend_table(tmp_path):
    res = CliRunner().invoke(main, ["run", "--duration", "0.3", "-q", "--no-report",
                                    "--set", "frontend.ransac_iterations=61",
                                    "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert ("[frontend] (ransac_iterations) is set, but a synthetic run has no front end: "
            "ignored") in res.output


def test_monte_carlo_says_once_that_it_ignores_the_frontend_table(tmp_path):
    res = CliRunner().invoke(main, ["montecarlo", "--seeds", "2", "--duration", "0.3",
                                    "--set", "frontend.ransac_iterations=61",
                                    "--out", str(tmp_path / "mc")])
    assert res.exit_code == 0, res.output
    assert res.output.count("[frontend] (ransac_iterations) is set, but a synthetic run "
                            "has no front end: ignored") == 1
