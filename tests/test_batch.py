"""satpose batch: sweep validation, case expansion, summary, resume and failures."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline import batch
from pipeline.batch import load_sweep, run_batch, summary_rows, sweep_keys
from pipeline.cli import main
from scenes.config import PAPER_SCENARIO, ScenarioError

SWEEP = f"""
config = "{PAPER_SCENARIO}"
mode = "synthetic"
[set]
"run.duration_s" = 2.0
[grid]
"run.seed" = [1, 2]
"estimation.attitude_method" = ["triad", "quest"]
[[case]]
name = "noisy"
"camera.pixel_noise_px" = 1.0
"""


def _write(tmp_path, text=SWEEP, name="sweep.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_cases_are_the_grid_then_the_explicit_ones(tmp_path):
    sw = load_sweep(_write(tmp_path))
    names = [c.name for c in sw.cases]
    assert names == ["case-000", "case-001", "case-002", "case-003", "noisy"]
    assert [c.overrides.get("run.seed") for c in sw.cases[:4]] == [1, 1, 2, 2]   # first key slowest
    assert [c.scenario.estimation.attitude_method for c in sw.cases[:4]] == [
        "triad", "quest", "triad", "quest"]
    assert all(c.scenario.run.duration_s == 2.0 for c in sw.cases)              # [set] in all
    assert sw.cases[4].scenario.camera.pixel_noise_px == 1.0


def test_a_sweep_over_front_end_settings(tmp_path):
    """[frontend] keys sweep like any other: each case's scenario holds its value, and the
    summary's columns name the key."""
    text = (f'config = "{PAPER_SCENARIO}"\nmode = "rendered"\n[grid]\n'
            '"frontend.ransac_iterations" = [60, 61]\n"frontend.edge_agree_px" = [0.125]\n')
    sw = load_sweep(_write(tmp_path, text))
    assert [c.scenario.frontend for c in sw.cases] == [
        {"ransac_iterations": 60, "edge_agree_px": 0.125},
        {"ransac_iterations": 61, "edge_agree_px": 0.125}]
    assert sweep_keys(sw) == (["frontend.ransac_iterations"], {"frontend.edge_agree_px": 0.125})
    # a key only some cases set: the others have the front end's default
    mixed = (f'config = "{PAPER_SCENARIO}"\nmode = "rendered"\n[[case]]\nname = "a"\n'
             '[[case]]\nname = "b"\n"frontend.edge_agree_px" = 0.125\n')
    sw = load_sweep(_write(tmp_path, mixed, "mixed.toml"))
    assert sweep_keys(sw) == (["frontend.edge_agree_px"], {})
    rows = summary_rows(sw, tmp_path, {}, ["frontend.edge_agree_px"])
    assert [r["frontend.edge_agree_px"] for r in rows] == [None, 0.125]
    # a synthetic sweep has no front end: its cases would not differ
    with pytest.raises(ScenarioError, match="a synthetic sweep has no front end"):
        load_sweep(_write(tmp_path, mixed.replace('"rendered"', '"synthetic"'), "syn.toml"))


@pytest.mark.parametrize("text, needle", [
    ('config = "x"\nbogus = 1\n', "key 'bogus'"),
    ('mode = "synthetic"\n', "key 'config'"),
    (f'config = "{PAPER_SCENARIO}"\nmode = "fast"\n', "key 'mode'"),
    (f'config = "{PAPER_SCENARIO}"\n[grid]\n"run.seed" = 3\n', "[grid] key 'run.seed'"),
    (f'config = "{PAPER_SCENARIO}"\n[[case]]\n"run.sede" = 3\n', "[[case]] #1"),
    (f'config = "{PAPER_SCENARIO}"\n[[case]]\nname = "a"\n[[case]]\nname = "a"\n', "unique"),
    (f'config = "{PAPER_SCENARIO}"\n[grid]\n"frontend.edge_agre_px" = [0.1, 0.2]\n',
     "frontend.edge_agre_px"),
])
def test_bad_sweeps_name_the_file_and_key(tmp_path, text, needle):
    p = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as err:
        load_sweep(p)
    assert str(p) in str(err.value) and needle in str(err.value)


def test_bad_sweep_is_one_message_and_exit_2(tmp_path):
    p = _write(tmp_path, f'config = "{PAPER_SCENARIO}"\n[[case]]\n"run.sede" = 3\n')
    res = CliRunner().invoke(main, ["batch", str(p), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "run.sede" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "o").exists()                     # nothing ran


def test_batch_runs_resumes_and_records_failures(tmp_path, monkeypatch):
    text = SWEEP.replace('"estimation.attitude_method" = ["triad", "quest"]\n', "")
    sw = load_sweep(_write(tmp_path, text))                  # case-000, case-001, noisy
    out = tmp_path / "out"
    import pipeline.run
    real_run = pipeline.run.run_scenario

    def flaky(scn, mode, run_dir, **kw):
        if run_dir.name == "noisy":
            raise RuntimeError("disk full")
        return real_run(scn, mode, run_dir, **kw)

    monkeypatch.setattr(pipeline.run, "run_scenario", flaky)
    rows = run_batch(sw, out, workers=1)
    monkeypatch.undo()
    by = {r["case"]: r for r in rows}
    assert by["case-000"]["status"] == by["case-001"]["status"] == "done"
    assert by["noisy"]["status"] == "failed" and by["noisy"]["error"] == "RuntimeError: disk full"
    assert not (out / "noisy" / "metrics.json").exists()
    # the summary carries each case's own metrics
    m = json.loads((out / "case-001" / "metrics.json").read_text())
    with open(out / "summary.csv", newline="") as f:
        table = {r["case"]: r for r in csv.DictReader(f)}
    assert np.isclose(float(table["case-001"]["com_err_final_x_mm"]),
                      m["translation"]["com_err_final_mm"][0])
    assert table["noisy"]["status"] == "failed"
    assert "disk full" in (out / "summary.md").read_text()
    # resume: finished cases are not run again, the failed one is
    stamp = (out / "case-000" / "metrics.json").stat().st_mtime_ns
    ran = []
    real = batch.run_case
    monkeypatch.setattr(batch, "run_case",
                        lambda case, *a: ran.append(case.name) or real(case, *a))
    said = []
    rows = run_batch(sw, out, workers=1, log=said.append)
    assert ran == ["noisy"]
    assert f"2 of 3 cases already done in {out} and kept, not run again: case-000, " \
        "case-001" in said
    assert (out / "case-000" / "metrics.json").stat().st_mtime_ns == stamp
    assert all(r["status"] == "done" for r in rows)
    # a skipped case keeps the wall time of the run that did it
    t000 = json.loads((out / "case-000" / "timing.json").read_text())["wall_s"]
    assert {r["case"]: r["wall_s"] for r in rows}["case-000"] == t000 > 0
    # a changed sweep reruns the case whose scenario changed
    sw2 = load_sweep(_write(tmp_path, text.replace("[1, 2]", "[1, 3]"), "sweep2.toml"))
    ran.clear()
    run_batch(sw2, out, workers=1)
    assert ran == ["case-001"]
    # a case whose metrics.json was cut short runs again; the others are kept
    mpath = out / "case-000" / "metrics.json"
    mpath.write_text(mpath.read_text()[:20])
    ran.clear()
    rows = run_batch(sw2, out, workers=1)
    assert ran == ["case-000"] and all(r["status"] == "done" for r in rows)
    # so does one whose metrics step never finished: timing.json is written again, with the
    # step's time, only once it is through
    tpath = out / "case-001" / "timing.json"
    timing = json.loads(tpath.read_text())
    del timing["report_s"]
    tpath.write_text(json.dumps(timing))
    ran.clear()
    rows = run_batch(sw2, out, workers=1)
    assert ran == ["case-001"] and "report_s" in json.loads(tpath.read_text())


def test_a_report_cut_short_leaves_the_case_to_run_again(tmp_path, monkeypatch):
    """Ctrl-C in a case's report step (outputs = "report", the metrics already written)
    stops the batch with the case unfinished: no metrics.json is left, and the next batch
    runs it and writes its report; a finished case whose report.md is gone runs again."""
    import pipeline.report
    text = (f'config = "{PAPER_SCENARIO}"\nmode = "synthetic"\noutputs = "report"\n'
            '[set]\n"run.duration_s" = 2.0\n[[case]]\nname = "one"\n')
    sw = load_sweep(_write(tmp_path, text))
    out = tmp_path / "out"

    def cut(run_dir, *a, **kw):                 # the metrics written, then Ctrl-C
        from pipeline.evaluate import compute_metrics, json_safe, run_series
        from pipeline.io import write_json
        write_json(run_dir / "metrics.json", json_safe(compute_metrics(*run_series(run_dir))))
        raise KeyboardInterrupt

    with monkeypatch.context() as mp:
        mp.setattr(pipeline.report, "build_report", cut)
        with pytest.raises(KeyboardInterrupt):
            run_batch(sw, out, workers=1)
    assert not (out / "one" / "metrics.json").exists()
    rows = run_batch(sw, out, workers=1)
    assert rows[0]["status"] == "done" and (out / "one" / "report.md").is_file()
    (out / "one" / "report.md").unlink()
    ran = []
    real = batch.run_case
    monkeypatch.setattr(batch, "run_case",
                        lambda case, *a: ran.append(case.name) or real(case, *a))
    rows = run_batch(sw, out, workers=1)
    assert ran == ["one"] and (out / "one" / "report.md").is_file()
    ran.clear()
    run_batch(sw, out, workers=1)
    assert ran == []                             # and now it is done


def test_the_example_sweep_is_valid():
    from pathlib import Path
    sw = load_sweep(Path(PAPER_SCENARIO).parent / "sweep_example.toml")
    assert len(sw.cases) == 6 and sw.mode == "synthetic"
    assert {c.scenario.estimation.measurement_noise for c in sw.cases} == {"paper", "propagated"}


def test_the_exposure_sweep_differs_in_the_exposure_only():
    """scenes/exposure_sweep.toml: the paper scenario at full resolution over 25 s, once at
    the fixed exposure, then with two meterings that may only shorten it."""
    from pathlib import Path
    sw = load_sweep(Path(PAPER_SCENARIO).parent / "exposure_sweep.toml")
    assert [c.name for c in sw.cases] == ["fixed-exposure", "auto-exposure-0.2ms",
                                          "highlight-metering-0.2ms"]
    fixed, ae, hl = (c.scenario for c in sw.cases)
    assert sw.mode == "rendered" and fixed.run.duration_s == 25.0
    assert fixed.render.resolution_px == (2048, 2048)
    assert not fixed.render.sensor.auto_exposure and ae.render.sensor.auto_exposure
    assert ae.render.sensor.exposure_max_s == fixed.render.sensor.exposure_s
    # nothing else differs: the same truth, seed and front end
    assert ae.with_overrides(**{"render.sensor.auto_exposure": False,
                                "render.sensor.exposure_max_s":
                                    fixed.render.sensor.exposure_max_s}) == fixed
    # the highlight metering: the same capped auto-exposure, target 0.9, halving when clipped
    assert hl.render.sensor.auto_exposure_target == 0.9
    assert hl.render.sensor.auto_exposure_clipped_step == 0.5
    assert hl.with_overrides(**{"render.sensor.auto_exposure_target": 0.5,
                                "render.sensor.auto_exposure_clipped_step": None}) == ae


def test_the_eclipse_sweep_enters_the_shadow_at_20_s():
    """scenes/eclipse_sweep.toml: its two cases put the eclipse entry at 20.0 s (the truth's
    cylindrical shadow) and differ only in the exposure."""
    from pathlib import Path

    from pipeline.truth import simulate_truth

    sw = load_sweep(Path(PAPER_SCENARIO).parent / "eclipse_sweep.toml")
    assert [c.name for c in sw.cases] == ["fixed-exposure", "auto-exposure-2ms"]
    assert sw.mode == "rendered"
    scn = sw.cases[0].scenario
    truth = simulate_truth(scn)
    first = float(truth.t[np.argmax(truth.eclipse)])
    assert first == pytest.approx(20.0) and truth.eclipse[truth.t >= 20.0].all()
    # the chaser keeps its place 9.94 m behind (the relative state of the paper scenario)
    paper = simulate_truth(scn.with_overrides(**{"orbit.target.mean_anomaly_deg": 0.0,
                                                 "orbit.chaser.mean_anomaly_deg": -8.5e-5}))
    np.testing.assert_allclose(truth.rho_lvlh, paper.rho_lvlh, atol=2e-3)
    ae = sw.cases[1].scenario.render.sensor
    assert ae.auto_exposure and ae.exposure_max_s == 0.002
    assert not scn.render.sensor.auto_exposure


def test_dotted_keys_of_set_and_case_tables_both_hold(tmp_path):
    """TOML's run.duration_s = ... under [set] and run.seed = ... under [[case]] are nested
    tables: the case's must not replace the [set] one."""
    from pipeline.batch import load_sweep
    from scenes.config import PAPER_SCENARIO
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'config = "{PAPER_SCENARIO}"\n[set]\nrun.duration_s = 0.3\n'
                     f'[[case]]\nname = "a"\nrun.seed = 1\n')
    (case,) = load_sweep(sweep).cases
    assert (case.scenario.run.seed, case.scenario.run.duration_s) == (1, 0.3)


def _md_table(text):
    """summary.md's table as a list of {column: cell} rows."""
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    return [dict(zip(head, (c.strip() for c in ln.strip("|").split("|")))) for ln in lines[2:]]


def test_summary_says_what_each_case_is(tmp_path):
    """A column per key that differs between cases (its value in each, the base scenario's
    where a case leaves it), the keys shared by all listed once above the table."""
    from scenes.config import load_scenario
    base = load_scenario(PAPER_SCENARIO)
    sw = load_sweep(_write(tmp_path))
    batch.write_summary(sw, tmp_path, {})                        # all pending: nothing runs
    md = (tmp_path / "summary.md").read_text()
    table = _md_table(md)
    assert [(r["case"], r["seed"], r["attitude_method"], r["pixel_noise_px"]) for r in table] == [
        ("case-000", "1", "triad", f"{base.camera.pixel_noise_px:.4g}"),
        ("case-001", "1", "quest", f"{base.camera.pixel_noise_px:.4g}"),
        ("case-002", "2", "triad", f"{base.camera.pixel_noise_px:.4g}"),
        ("case-003", "2", "quest", f"{base.camera.pixel_noise_px:.4g}"),
        ("noisy", str(base.run.seed), base.estimation.attitude_method, "1")]
    assert "All cases: run.duration_s = 2" in md
    assert not any("duration_s" in c for c in table[0])          # no column for a shared key
    # summary.csv: the same values under the dotted keys, after its columns as they were
    with open(tmp_path / "summary.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    old = ["case", "status", "wall_s", "error", *(c for c, _, _ in batch.SUMMARY_METRICS)]
    assert reader.fieldnames[:len(old)] == old
    assert [(r["run.seed"], r["camera.pixel_noise_px"]) for r in rows][3:] == [("2", "0.5"),
                                                                                ("2014", "1.0")]
    assert "run.duration_s" not in reader.fieldnames
    # two keys with one last name keep as much of their path as tells them apart
    two = _write(tmp_path, f'config = "{PAPER_SCENARIO}"\n[[case]]\n'
                           f'"orbit.target.mean_anomaly_deg" = 0.0\n'
                           f'"orbit.chaser.mean_anomaly_deg" = -1e-4\n[[case]]\n'
                           f'"orbit.target.mean_anomaly_deg" = 1.0\n'
                           f'"orbit.chaser.mean_anomaly_deg" = 0.9999\n', "two.toml")
    batch.write_summary(load_sweep(two), tmp_path, {})
    md = (tmp_path / "summary.md").read_text()
    assert [r["target.mean_anomaly_deg"] for r in _md_table(md)] == ["0", "1"]
    assert [r["chaser.mean_anomaly_deg"] for r in _md_table(md)] == ["-0.0001", "0.9999"]
    assert "All cases" not in md
    # a list value as the sweep file writes it
    res = _write(tmp_path, f'config = "{PAPER_SCENARIO}"\n[grid]\n'
                           f'"render.resolution_px" = [[64, 64], [96, 96]]\n', "res.toml")
    batch.write_summary(load_sweep(res), tmp_path, {})
    md = (tmp_path / "summary.md").read_text()
    assert [r["resolution_px"] for r in _md_table(md)] == ["[64, 64]", "[96, 96]"]
    with open(tmp_path / "summary.csv", newline="") as f:
        assert [r["render.resolution_px"] for r in csv.DictReader(f)] == ["[64, 64]",
                                                                          "[96, 96]"]


def test_summary_wall_s_is_the_runs_as_its_metrics_give_it(tmp_path):
    """wall_s is timing.json's (the run without its metrics/report, as metrics.json and the
    report give it), run or resumed; wall_with_report_s adds the metrics step."""
    p = _write(tmp_path, f'config = "{PAPER_SCENARIO}"\n[set]\n"run.duration_s" = 1.0\n'
                         f'[grid]\n"run.seed" = [1]\n')
    out = tmp_path / "out"
    for _ in range(2):                                           # run, then resume (skipped)
        res = CliRunner().invoke(main, ["batch", str(p), "--out", str(out), "-q"])
        assert res.exit_code == 0, res.output
        timing = json.loads((out / "case-000" / "timing.json").read_text())
        m = json.loads((out / "case-000" / "metrics.json").read_text())
        with open(out / "summary.csv", newline="") as f:
            (row,) = csv.DictReader(f)
        assert float(row["wall_s"]) == timing["wall_s"] == m["timing"]["wall_s"] > 0
        assert timing["report_s"] > 0
        assert float(row["wall_with_report_s"]) == pytest.approx(
            timing["wall_s"] + timing["report_s"], rel=1e-12)
        (md,) = _md_table((out / "summary.md").read_text())
        assert md["wall_s"] == f"{timing['wall_s']:.4g}"


def test_a_dask_scheduler_runs_the_cases_as_the_local_pool_does(tmp_path):
    """--scheduler: the cases go to a dask scheduler's workers (here one in this process)
    and give the same estimates as a local run; a rerun finds them done."""
    distributed = pytest.importorskip("distributed")
    p = _write(tmp_path, f'config = "{PAPER_SCENARIO}"\n[set]\n"run.duration_s" = 1.0\n'
                         f'[grid]\n"run.seed" = [1, 2]\n')
    run_batch(load_sweep(p), tmp_path / "local")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        res = CliRunner().invoke(main, ["batch", str(p), "--out", str(tmp_path / "dask"), "-q",
                                        "--scheduler", cluster.scheduler_address])
        assert res.exit_code == 0, res.output
        for case in ("case-000", "case-001"):
            a = (tmp_path / "local" / case / "estimates.csv").read_text()
            assert (tmp_path / "dask" / case / "estimates.csv").read_text() == a
        rows = list(csv.DictReader(open(tmp_path / "dask" / "summary.csv", newline="")))
        assert [r["status"] for r in rows] == ["done", "done"]
        again = run_batch(load_sweep(p), tmp_path / "dask", scheduler=cluster.scheduler_address)
        assert [r["status"] for r in again] == ["done", "done"]


def test_a_scheduler_that_does_not_answer_is_one_error_and_writes_nothing(tmp_path,
                                                                          monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(batch, "SCHEDULER_TIMEOUT_S", 1.0)
    p = _write(tmp_path)
    res = CliRunner().invoke(main, ["batch", str(p), "--out", str(tmp_path / "b"),
                                    "--scheduler", "tcp://127.0.0.1:9"])
    assert res.exit_code == 2, res.output
    assert "no dask scheduler answers there" in res.output and "dask worker" in res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "b").exists()
    res = CliRunner().invoke(main, ["batch", str(p), "--out", str(tmp_path / "b"),
                                    "--workers", "2", "--scheduler", "tcp://127.0.0.1:9"])
    assert res.exit_code == 2 and "give one of them" in res.output
    assert not (tmp_path / "b").exists()


def test_a_rendered_case_on_a_dask_worker_takes_its_share_of_the_cores(monkeypatch, tmp_path):
    """drjit threads on a worker: its machine's cores over the workers the scheduler has on
    that machine; workers of several task threads are refused, and a case whose files the
    worker wrote where this machine cannot see them is failed, not done."""
    import os
    distributed = pytest.importorskip("distributed")
    got = []
    monkeypatch.setattr(batch, "_worker_init", lambda threads, rendered: got.append(threads))
    monkeypatch.setattr(batch, "run_case", lambda *a: {"status": "done", "wall_s": 1.0,
                                                       "error": "", "wall_with_report_s": 1.0})
    monkeypatch.setattr(batch, "_WORKER_THREADS_SET", False)
    p = _write(tmp_path, f'config = "{PAPER_SCENARIO}"\nmode = "rendered"\n[set]\n'
                         f'"run.duration_s" = 0.2\n"render.resolution_px" = [64, 64]\n')
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        rows = run_batch(load_sweep(p), tmp_path / "b", scheduler=cluster.scheduler_address)
    assert got == [max(1, (os.cpu_count() or 1) // 2)]           # two workers on this host
    assert rows[0]["status"] == "failed" and "cannot see it" in rows[0]["error"]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        with pytest.raises(batch.SchedulerError, match="--nthreads 1"):
            run_batch(load_sweep(p), tmp_path / "c", scheduler=cluster.scheduler_address)
    assert not (tmp_path / "c").exists()


def test_a_stopped_batch_restarts_the_workers_still_running_its_cases(tmp_path):
    """dask cannot stop a running task: cancelled, it runs on in the worker's thread (and
    a batch case would go on writing behind the rerun).  _stop_running restarts the worker
    that runs one of the keys and leaves the idle one alone."""
    import os
    import time
    distributed = pytest.importorskip("distributed")
    beat = tmp_path / "beat"

    def heartbeat(path):                     # pickled by value: a worker needs no import
        import time
        for _ in range(1200):
            with open(path, "a") as f:
                f.write(".")
            time.sleep(0.05)

    def growth(wait_s=1.0):
        before = os.path.getsize(beat)
        time.sleep(wait_s)
        return os.path.getsize(beat) - before

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster.scheduler_address) as client:
        fut = client.submit(heartbeat, str(beat), key="satpose-beat-1", pure=False)
        deadline = time.time() + 60
        while not beat.exists() and time.time() < deadline:
            time.sleep(0.1)
        (runner,) = [w for w, keys in client.processing().items() if keys]
        idle = set(client.nthreads()) - {runner}
        client.cancel([fut])
        assert growth() > 0                  # the bug: a cancelled task runs on
        restarted = batch._stop_running(client, {"satpose-beat-1"})
        assert restarted == [runner]
        assert growth() == 0
        deadline = time.time() + 30
        while (runner in client.nthreads() or len(client.nthreads()) < 2) and \
                time.time() < deadline:
            time.sleep(0.1)
        assert runner not in client.nthreads() and idle <= set(client.nthreads())
        assert len(client.nthreads()) == 2            # the nanny started it again


def test_an_interrupted_batch_on_a_scheduler_stops_its_own_cases(tmp_path, monkeypatch):
    """Ctrl-C while a case runs on a scheduler's worker: the interrupt goes on to the
    command, the worker is restarted and the case never writes its metrics (a rerun runs
    it).  Under a worker without a nanny the batch says the case runs on."""
    import time
    import pipeline.run as run_mod
    distributed = pytest.importorskip("distributed")
    p = _write(tmp_path, f'config = "{PAPER_SCENARIO}"\n[set]\n"run.duration_s" = 1.0\n'
                         f'[grid]\n"run.seed" = [1, 2, 3]\n')
    cases = ("case-000", "case-001", "case-002")
    # a 1 s case writes its directory 0.05 s before its end (the truth and measurements
    # come first): each case sleeps after run_scenario, in its worker, so that it is
    # still running when the Ctrl-C comes (a real case runs for minutes)
    hold_s = 3.0
    slow = tmp_path / "slow_cases.py"
    slow.write_text(f"import time\nimport pipeline.run as run_mod\n"    # once a process
                    f"_real = getattr(run_mod, '_unheld', run_mod.run_scenario)\n\n\n"
                    f"def _held(*a, **k):\n    out = _real(*a, **k)\n"
                    f"    time.sleep({hold_s})\n    return out\n\n\n"
                    f"run_mod._unheld, run_mod.run_scenario = _real, _held\n")
    real = run_mod.run_scenario

    def held(*a, **k):                       # the same, for the in-process worker
        out = real(*a, **k)
        time.sleep(hold_s)
        return out

    def ctrl_c(name, st):
        # once the next case has begun (its directory exists; it passed the batch's stop
        # event): on a loaded machine the worker may not have taken it up yet, and then
        # nothing runs on
        deadline = time.time() + 60.0
        while not any((out / c).exists() for c in cases if c != name):
            assert time.time() < deadline, "the next case never started"
            time.sleep(0.05)
        raise KeyboardInterrupt

    for processes in (True, False):
        out, said = tmp_path / f"b{processes}", []
        if processes:                        # a worker process imports the file at start
            extra = {"preload": [str(slow)]}
        else:
            extra = {}
            monkeypatch.setattr(run_mod, "run_scenario", held)
        with distributed.LocalCluster(n_workers=1, threads_per_worker=1,
                                      processes=processes, dashboard_address=None,
                                      **extra) as cluster:
            with pytest.raises(KeyboardInterrupt):
                run_batch(load_sweep(p), out, on_case=ctrl_c, log=said.append,
                          scheduler=cluster.scheduler_address)
            # the case left running ends within hold_s (+ 0.05 s); killed, it never does
            deadline = time.time() + (hold_s + 5.0 if processes else 60.0)
            while time.time() < deadline:
                done = [c for c in cases if (out / c / "metrics.json").is_file()]
                if len(done) == 2:
                    break
                time.sleep(0.2)
        if processes:
            assert len(done) == 1, done      # only the one that ended before the Ctrl-C
            assert said and all("restarting worker" in m for m in said), said
        else:
            assert len(done) == 2, done      # the running one ran on, as said
            assert len(said) == 1 and "without a nanny" in said[0], said


def test_a_case_stopped_by_a_signal_stops_the_batch_not_only_the_case(tmp_path, monkeypatch):
    """A Ctrl-C inside mi.render comes back as drjit's RuntimeError: run_case passes it on
    (the batch stops, to be resumed) instead of recording the case as failed."""
    import pipeline.run as run_mod

    def ctrl_c_in_render(*a, **k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise RuntimeError("drjit.custom(<mitsuba.python.util._RenderOp>): error") from exc

    monkeypatch.setattr(run_mod, "run_scenario", ctrl_c_in_render)
    sw = load_sweep(_write(tmp_path))
    with pytest.raises(RuntimeError, match="drjit"):
        batch.run_case(sw.cases[0], "synthetic", "metrics", tmp_path / "c")
    monkeypatch.setattr(run_mod, "run_scenario",
                        lambda *a, **k: (_ for _ in ()).throw(ValueError("a filter stopped")))
    st = batch.run_case(sw.cases[0], "synthetic", "metrics", tmp_path / "c")
    assert st["status"] == "failed" and "a filter stopped" in st["error"]


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").path.isdir("/proc/self"), reason="needs Linux /proc")
def test_a_terminated_local_batch_stops_its_workers_and_leaks_no_semaphore(tmp_path):
    """SIGTERM to `batch --workers 2` while both cases run: exit 143 at once, the workers
    gone, and no multiprocessing warning on stderr (tqdm's per-worker multiprocessing lock
    was reported as a leaked semaphore once the workers were terminated).  Linux (/proc)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    sweep = _write(tmp_path, f"""
config = "{PAPER_SCENARIO}"
mode = "synthetic"
[set]
"run.duration_s" = 600.0
[grid]
"run.seed" = [1, 2]
""")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    p = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "batch", str(sweep), "--out",
                          str(out), "--workers", "2", "-q"], stderr=subprocess.PIPE, text=True,
                         env=env)
    try:
        deadline = time.monotonic() + 120.0
        # both workers are past their case's measurement loop (its tqdm made) and estimate,
        # ~30 s for 600 s on this machine
        while not all((out / c / "measurements.csv").is_file()
                      for c in ("case-000", "case-001")):
            assert p.poll() is None, f"the batch ended early: exit {p.returncode}"
            assert time.monotonic() < deadline, "the cases did not reach their estimation"
            time.sleep(0.2)
        workers = _children(p.pid)
        p.send_signal(signal.SIGTERM)
        err = p.communicate(timeout=60)[1]
    finally:
        p.kill()
    assert p.returncode == 143, err
    assert len(workers) >= 3, workers              # two workers and the resource tracker
    deadline = time.monotonic() + 10.0
    while any(_running(w) for w in workers):
        assert time.monotonic() < deadline, [w for w in workers if _running(w)]
        time.sleep(0.1)
    assert "terminated; the same command resumes" in err
    assert "leaked" not in err and "Traceback" not in err, err
    assert not (out / "case-000" / "metrics.json").exists()


def _children(pid: int) -> list[int]:
    """The live processes whose parent is ``pid`` (Linux /proc)."""
    import pathlib
    out = []
    for st in pathlib.Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in st.read_text().splitlines()
                          if ":\t" in line)
        except OSError:                     # gone meanwhile
            continue
        if int(fields.get("PPid", "0").strip()) == pid:
            out.append(int(st.parent.name))
    return out


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (Linux /proc)."""
    try:
        status = open(f"/proc/{pid}/status").read()
    except OSError:
        return False
    return "\nState:\tZ" not in status


@pytest.mark.render
def test_a_sweep_on_one_renders_images_renders_nothing_and_refuses_other_images(tmp_path):
    """``images``: every case of a rendered sweep estimates from one render's images (its
    run directory links to them, the render is left as it was, summary.md says so); a
    sweep whose cases need frames or images the render does not hold, or a synthetic one,
    is refused before anything runs, naming the sweep file, the case and the key."""
    base = ["--duration", "0.2", "--set", "render.resolution_px=[96,96]"]
    res = CliRunner().invoke(main, ["render", *base, "-q", "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    before = {p: p.read_bytes() for p in sorted((tmp_path / "r").rglob("*")) if p.is_file()}
    head = (f'config = "{PAPER_SCENARIO}"\nmode = "rendered"\nimages = "r"\n[set]\n'
            f'"run.duration_s" = 0.2\n"render.resolution_px" = [96, 96]\n')
    p = _write(tmp_path, head + '[grid]\n"estimation.attitude_method" = ["rigid", "quest"]\n')
    rows = run_batch(load_sweep(p), tmp_path / "b")
    assert [r["status"] for r in rows] == ["done", "done"], rows
    for case in ("case-000", "case-001"):
        link = tmp_path / "b" / case / "images"
        assert link.is_symlink() and link.resolve() == (tmp_path / "r/images").resolve()
    after = {p: p.read_bytes() for p in sorted((tmp_path / "r").rglob("*")) if p.is_file()}
    assert after == before
    assert f"those of {tmp_path / 'r'}" in (tmp_path / "b/summary.md").read_text()
    import shutil
    shutil.copytree(tmp_path / "r", tmp_path / "b2/case-000")   # a case with its own images
    with pytest.raises(ScenarioError) as err:
        run_batch(load_sweep(p), tmp_path / "b2")
    for w in ("case case-000: key 'images'", "holds images of its own", "drop the sweep's"):
        assert w in str(err.value), (w, str(err.value))
    assert not (tmp_path / "b2/case-001").exists()
    for text, words in (
            (head + '[[case]]\n"run.duration_s" = 0.5\n',
             ["[[case]] #1: key 'images'", "frame 3 (t = 0.3 s) is not rendered there"]),
            (head + '[grid]\n"render.spp" = [16, 4]\n',
             ["grid render.spp=4: key 'images'", "render.spp = 16 there, 4 here"]),
            (head.replace('"rendered"', '"synthetic"'), ["key 'images'", "only with mode"])):
        with pytest.raises(ScenarioError) as err:
            load_sweep(_write(tmp_path, text, "bad.toml"))
        for w in ("bad.toml", *words):
            assert w in str(err.value), (w, str(err.value))


@pytest.mark.render
def test_a_sweep_on_one_runs_measurements_runs_only_the_back_end_and_refuses_other_ones(
        tmp_path, monkeypatch):
    """``measurements``: every case of a rendered sweep estimates from one rendered run's
    front-end output (no front end runs, nothing is written there, summary.md says so); a
    case that differs from that run in more than [estimation] and [evaluation], a sweep that
    also names ``images``, or a synthetic one, is refused before anything runs, naming the
    sweep file, the case and the key."""
    base = ["--duration", "0.2", "--set", "render.resolution_px=[96,96]"]
    res = CliRunner().invoke(main, ["run", "--mode", "rendered", *base, "-q", "--no-report",
                                    "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    before = {p: p.read_bytes() for p in sorted((tmp_path / "r").rglob("*")) if p.is_file()}
    head = (f'config = "{PAPER_SCENARIO}"\nmode = "rendered"\nmeasurements = "r"\n[set]\n'
            f'"run.duration_s" = 0.2\n"render.resolution_px" = [96, 96]\n')
    grid = '[grid]\n"estimation.kf.z_bias_rendered_mm" = [5.0, 2.0]\n'
    own = _write(tmp_path, head.replace('measurements = "r"', 'images = "r"') + grid,
                 "own.toml")                     # the cases' own front end, on r's images
    assert [r["status"] for r in run_batch(load_sweep(own), tmp_path / "b")] == ["done"] * 2
    import pipeline.rendered as rendered

    def no(*a, **k):
        raise AssertionError("the front end ran")
    monkeypatch.setattr(rendered, "FrontEnd", no)
    p = _write(tmp_path, head + grid)
    rows = run_batch(load_sweep(p), tmp_path / "b")   # not done yet: their own front end's
    assert [r["status"] for r in rows] == ["done", "done"], rows
    for case in ("case-000", "case-001"):
        d = tmp_path / "b" / case
        assert (d / "measurements.csv").read_bytes() == (tmp_path / "r/measurements.csv"
                                                         ).read_bytes()
        assert json.loads((d / "metrics.json").read_text())["front_end"][
            "measurements_from"] == str((tmp_path / "r").absolute())
    after = {p: p.read_bytes() for p in sorted((tmp_path / "r").rglob("*")) if p.is_file()}
    assert after == before
    assert f"Measurements: those of {tmp_path / 'r'}" in (tmp_path / "b/summary.md").read_text()
    fe = json.loads((tmp_path / "r/front_end.json").read_text())
    fe["config"]["ransac_iterations"] = 7        # as if a default had changed since
    (tmp_path / "r/front_end.json").write_text(json.dumps(fe))
    res = CliRunner().invoke(main, ["batch", str(p), "-q", "--out", str(tmp_path / "b3")])
    assert res.exit_code == 0, res.output
    assert "every case: the measurements of" in res.output, res.output
    assert "frontend.ransac_iterations = 7" in res.output
    for text, words in (
            (head + '[grid]\n"frontend.ransac_iterations" = [61, 62]\n',
             ["grid frontend.ransac_iterations=61: key 'measurements'",
              "holds the measurements of another scenario", "frontend"]),
            (head + '[[case]]\n"run.duration_s" = 0.1\n',
             ["[[case]] #1: key 'measurements'", "run.duration_s = 0.2 there, 0.1 here"]),
            (head.replace('measurements = "r"', 'measurements = "r"\nimages = "r"'),
             ["keys 'images' and 'measurements'", "give one of them"]),
            (head.replace('"rendered"', '"synthetic"'), ["key 'measurements'",
                                                         "only with mode"])):
        with pytest.raises(ScenarioError) as err:
            load_sweep(_write(tmp_path, text, "bad.toml"))
        for w in ("bad.toml", *words):
            assert w in str(err.value), (w, str(err.value))
