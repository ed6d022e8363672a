"""One run: truth -> measurements (synthetic or rendered) -> back end -> files -> report.

A run directory holds (DESIGN.md contracts): scenario.toml (resolved, with seed and
version), truth.csv, measurements.csv, estimates.csv, metrics.json, figures/*.png,
report.md; rendered mode adds images/, camera.json and labels.json.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import tomli_w

from pipeline import __version__
from pipeline.io import remove_stale_temporaries, write_csv, write_json, write_text
from pipeline.rig import StereoRig
from pipeline.synthetic import MEASUREMENT_COLUMNS, FrameRecord, chaser_poses, measure_sequence
from pipeline.truth import Truth, simulate_truth
from scenes.config import (Scenario, ScenarioError, flatten_overrides, load_scenario,
                           scenario_to_dict)

Mode = Literal["synthetic", "rendered"]


def resolve(scn: Scenario, mode: Mode, source: str = "") -> Scenario:
    """The scenario as this run uses it, with version, mode and source recorded."""
    return scn.with_overrides(**{"meta.satpose_version": __version__, "meta.mode": mode,
                                 "meta.source": source, "meta.measurements_from": ""})


# what the images of a rendered run do not depend on: a run whose scenario differs only
# here resumes its images and estimates afresh.  "section.key" names one key of a section.
# run.duration_s: the truth is integrated from t = 0 with steps that do not depend on the
# end time (only the last steps differ: 150 s against 300 s, ≤ 1.1e-11 m in the relative
# position, 2e-13 in the attitude quaternion), so a longer run renders only the frames
# past the old end and a shorter one reads the first frames
NOT_IN_IMAGES = ("meta", "synthetic", "frontend", "estimation", "evaluation", "montecarlo",
                 "run.duration_s")

# what a rendered run's measurements do not depend on: a run whose scenario differs from
# another rendered run's only here may estimate from that run's front-end output
# (``satpose run --measurements``, :func:`check_measurements_from`) instead of running the
# front end again on the same images
NOT_IN_MEASUREMENTS = ("meta", "synthetic", "estimation", "evaluation", "montecarlo")
# what such a run takes from the other beside measurements.csv: the front end's bookkeeping
# and the truth labels, glints and rig the evaluation reads (glints.npz where it was written)
FRONT_END_FILES = ("camera.json", "labels.json", "front_end.json", "glints.npz")


UNREADABLE = "its scenario.toml does not read (cut short or edited?)"


def scenario_difference(run_dir: Path, scn: Scenario,
                        ignore: tuple[str, ...] = ("meta",)) -> str | None:
    """None when run_dir/scenario.toml is this scenario, the sections or "section.key" keys
    ``ignore`` (default: the [meta] block) aside; else what differs, for a message: the
    first key that does, as "key = old there, new here" (and how many more)."""
    try:
        old = load_scenario(run_dir / "scenario.toml")
    except ScenarioError:
        return UNREADABLE
    diff = differing_keys(old, scn, ignore)
    if not diff:
        return None
    key, there, here = diff[0]
    more = f", and {len(diff) - 1} more key{'s' * (len(diff) > 2)}" if len(diff) > 1 else ""
    return f"{key} = {there!r} there, {here!r} here{more}"


def differing_keys(a: Scenario, b: Scenario, ignore: tuple[str, ...] = ("meta",)
                   ) -> list[tuple[str, object, object]]:
    """(dotted key, value in a, value in b) of every key whose value differs between two
    scenarios, sorted by key; the sections or "section.key" keys ``ignore`` (default: the
    [meta] block) aside."""
    fa, fb = flatten_overrides(a.model_dump()), flatten_overrides(b.model_dump())

    def kept(key: str) -> bool:
        return not any(key == n or key.startswith(n + ".") for n in ignore)
    return [(k, fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb))
            if kept(k) and fa.get(k) != fb.get(k)]


def same_scenario(run_dir: Path, scn: Scenario, ignore: tuple[str, ...] = ("meta",)) -> bool:
    """Whether run_dir/scenario.toml is this scenario (:func:`scenario_difference`)."""
    return scenario_difference(run_dir, scn, ignore) is None


def frontend_ignored(scn: Scenario) -> str:
    """The warning for a synthetic run (or Monte Carlo) whose scenario sets [frontend]."""
    return (f"[frontend] ({', '.join(sorted(scn.frontend))}) is set, but a synthetic run has "
            f"no front end: ignored")


def check_resumable(scn: Scenario, run_dir: Path) -> None:
    """Refuse to resume rendered frames that another scenario produced.

    A directory that already holds images is resumed frame by frame; that is only right
    when its scenario.toml renders the same images: the same scenario, the sections
    ``NOT_IN_IMAGES`` aside (estimation settings may change between runs: the front end
    and the estimators run again on the images).  Raises ScenarioError otherwise.
    """
    if not (run_dir / "images").is_dir() or not (run_dir / "scenario.toml").is_file():
        return
    check_same_scenario(run_dir, scn, "images", "run again", ignore=NOT_IN_IMAGES)


def check_same_scenario(run_dir: Path, scn: Scenario, holds: str, rerun: str,
                        ignore: tuple[str, ...] = ("meta",),
                        error: type[Exception] = ScenarioError) -> None:
    """Raise ``error`` naming run_dir when its scenario.toml does not read, or is another
    scenario than ``scn`` (:func:`scenario_difference`, naming the key).  ``holds``: what
    run_dir holds ("images", "a run"); ``rerun``: what follows its removal."""
    diff = scenario_difference(run_dir, scn, ignore)
    if diff == UNREADABLE:
        raise error(f"{run_dir}: holds {holds}, but {diff}; remove that directory and {rerun}")
    if diff is not None:
        raise error(f"{run_dir}: holds {holds} of another scenario ({diff}); choose another "
                    f"--out or remove that directory")


# what a run derives from its measurements: a run into an existing run directory removes
# them first, so that none of an earlier run's is left beside this one's (with --no-report,
# or when this run stops early); the images, labels, glints and camera.json stay (they
# depend only on the scenario's image part, check_resumable)
DERIVED = ("measurements.csv", "estimates.csv", "covariances.npz", "feature_map.json",
           "map_fits.npz",
           "front_end.json", "timing.json", "metrics.json", "report.md", "figures")


def _written_scenario(run_dir: Path) -> Scenario | None:
    """run_dir/scenario.toml when satpose wrote it (resolve() records the version there; a
    scenario file a user keeps under that name has none), else None."""
    path = run_dir / "scenario.toml"
    if not path.is_file():
        return None
    try:
        scn = load_scenario(path)
    except ScenarioError:
        return None
    return scn if scn.meta.satpose_version else None


def scenario_unreadable(run_dir: Path) -> bool:
    """Whether run_dir holds a scenario.toml that does not load (cut short or edited,
    satpose's or not: the directory is then named with that, not as someone else's)."""
    if not (run_dir / "scenario.toml").is_file():
        return False
    try:
        load_scenario(run_dir / "scenario.toml")
    except ScenarioError:
        return True
    return False


def _holds_files(run_dir: Path) -> bool:
    """Whether run_dir holds anything but the temporaries of atomic writes in flight (a
    shard that started a moment earlier, or one killed while writing)."""
    return any(not (p.name.startswith(".") and ".tmp" in p.name) for p in run_dir.iterdir())


def _usable_dir(run_dir: Path) -> Scenario | None:
    """The satpose scenario of ``run_dir`` (None: a new or empty directory); raises
    ScenarioError when run_dir is a file, or a directory with files that satpose did not
    write (a run would write among them, and remove what it takes for its own)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ScenarioError(f"{run_dir}: exists and is not a directory; choose another --out")
    if not run_dir.is_dir():
        return None
    scn = _written_scenario(run_dir)
    if scn is None and _holds_files(run_dir):
        if scenario_unreadable(run_dir):
            raise ScenarioError(f"{run_dir}: {UNREADABLE}; if satpose wrote it, remove "
                                f"that directory and run again, else choose another --out")
        raise ScenarioError(f"{run_dir}: not empty and not a satpose run directory (no "
                            f"scenario.toml written by satpose); choose a new or empty --out")
    return scn


def check_group_dir(out_dir: Path, what: str, ours: Callable[[Path], bool]) -> None:
    """Refuse the --out of a command that writes one run directory per seed or case under
    it (``what``: "Monte Carlo", "batch") when it is a file, one run's directory, or holds
    entries ``ours`` (a path under out_dir -> bool) does not claim: the command would write
    among them, and a report of that run would take its consistency.json.  Raises
    ScenarioError naming the directory and the fix."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ScenarioError(f"{out_dir}: exists and is not a directory; choose another --out")
    if not out_dir.is_dir():
        return
    if _written_scenario(out_dir) is not None:
        raise ScenarioError(f"{out_dir}: holds one run (its scenario.toml); a {what} writes a "
                            f"run directory per {'seed' if what == 'Monte Carlo' else 'case'} "
                            f"under its --out; choose a new or empty --out")
    foreign = sorted(p.name for p in out_dir.iterdir()          # hidden: .DS_Store, .nfs*,
                     if not ours(p) and not p.name.startswith("."))  # temporaries in flight
    if foreign:
        more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
        raise ScenarioError(f"{out_dir}: holds {foreign[0]!r}{more}, which a {what} does not "
                            f"write; choose a new or empty --out")


def prepare_run_dir(run_dir: Path, log: Callable[[str], None] = lambda s: None) -> None:
    """Make ``run_dir`` ready for a run: refuse a directory that holds files satpose did not
    write (:func:`_usable_dir`), remove the temporaries a killed run left there
    (:func:`pipeline.io.remove_stale_temporaries`, said in ``log``) and an earlier run's
    DERIVED files.  Raises ScenarioError naming the directory."""
    earlier = _usable_dir(run_dir)               # None: new or empty (temporaries aside)
    if not run_dir.is_dir():
        return
    remove_stale_temporaries(run_dir, log)
    if earlier is None:
        return
    for name in DERIVED:
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def check_render_dir(run_dir: Path) -> None:
    """Refuse to render into ``run_dir`` when it is not a directory, holds files satpose did
    not write (:func:`_usable_dir`), or holds a finished run: rendering rewrites
    scenario.toml and truth.csv, which would then not be those of its estimates.  Raises
    ScenarioError."""
    scn = _usable_dir(run_dir)
    src = linked_images(run_dir)
    if src is not None:
        raise ScenarioError(f"{run_dir}: its images are those of {src} (a run made with "
                            f"--images or --measurements); render there (`satpose render "
                            f"--out {src}`), or choose another --out")
    if scn is None or not (run_dir / "estimates.csv").exists():
        return
    if scn.meta.mode == "synthetic":
        raise ScenarioError(f"{run_dir}: holds a synthetic run; rendering into it would leave "
                            f"its estimates beside another truth.csv; choose another --out")
    raise ScenarioError(f"{run_dir}: holds a finished run (estimates.csv); `satpose run --mode "
                        f"rendered --out {run_dir}` renders what is missing and estimates "
                        f"again, or choose another --out")


def check_run_out(scn: Scenario, mode: Mode, run_dir: Path,
                  images_from: Path | None = None,
                  measurements_from: Path | None = None) -> Path | None:
    """The checks of ``run_dir`` that :func:`run_scenario` makes first (a foreign directory,
    images of another scenario, another directory's images: :func:`check_images_from`,
    another run's measurements: :func:`check_measurements_from`), for a caller that has
    something to say before the run: one error, not a warning and then the error.  Returns
    the directory the run's images come from when they are another's (``images_from``, else
    the one run_dir/images links to; None with ``measurements_from``, which brings its
    own), else None.  Raises ScenarioError."""
    scn = resolve(scn, mode)
    for option, value in (("--images", images_from), ("--measurements", measurements_from)):
        if value is not None and mode != "rendered":
            raise ScenarioError(f"{option} {value}: only with --mode rendered (a synthetic "
                                f"run measures without images)")
    if measurements_from is not None:
        if images_from is not None:
            raise ScenarioError(f"--images {images_from} and --measurements "
                                f"{measurements_from}: give one of them (a run on another's "
                                f"measurements takes that run's images with them)")
        _usable_dir(run_dir)
        check_measurements_from(scn, Path(measurements_from), run_dir)
        return None
    src = images_from if images_from is not None else linked_images(run_dir)
    if src is None or mode != "rendered" or not (run_dir / "images").is_symlink():
        check_resumable(scn, run_dir)       # (a link's images: check_images_from's source)
    _usable_dir(run_dir)
    if src is not None and mode == "rendered":
        check_images_from(scn, Path(src), run_dir,
                          None if images_from is not None
                          else f"{run_dir}/images links to {src}")
        return Path(src)
    return None


def linked_images(run_dir: Path) -> Path | None:
    """The directory whose images/ run_dir/images links to, when that is the link a run
    with --images made (to the images/ of a directory satpose wrote, or of one no longer
    there), else None: no link, or one made by hand to keep the images elsewhere, which
    the run renders into as into its own."""
    link = Path(run_dir) / "images"
    if not link.is_symlink():
        return None
    target = link.resolve()
    src = target.parent
    if target.name != "images" or src == Path(run_dir).resolve():
        return None
    return src if not src.exists() or _written_scenario(src) is not None else None


def first_missing_frame(src: Path, n_frames: int) -> int | None:
    """The first of frames 0 … n_frames − 1 whose images or metadata src does not hold
    (None: it holds every one)."""
    from pipeline.render_run import frame_on_disk
    return next((k for k in range(n_frames) if not frame_on_disk(src, k)), None)


def check_images_from(scn: Scenario, src: Path, run_dir: Path | None,
                      via: str | None = None, in_sweep: bool = False) -> None:
    """Refuse to estimate in ``run_dir`` from the images of ``src`` (``satpose run --images``,
    a sweep's ``images``: ``in_sweep``) unless src is another directory that satpose
    rendered into, of the same scenario's image part (``NOT_IN_IMAGES`` aside), holding
    every frame of this run, and run_dir lies outside it and holds no images of its own
    (run_dir None: src alone is checked).  Such a run never renders: nothing is written
    into src.  Raises ScenarioError naming src (``via``: how the run came to it, for the
    message; default the option) and the fix."""
    src = Path(src)
    name = f"--images {src}" if via is None else via
    if not src.is_dir():
        raise ScenarioError(f"{name}: no such directory; give the render's directory"
                            + (" (--images DIR: where it is now)"
                               if via is not None and not in_sweep else ""))
    if run_dir is not None and Path(run_dir).resolve().is_relative_to(src.resolve()):
        out = "the case's directory" if in_sweep else "the run's --out"
        where = "that directory" if Path(run_dir).resolve() == src.resolve() else "inside it"
        fix = ("choose the batch's --out outside it" if in_sweep else
               "choose an --out outside it, or leave --images out to estimate in that "
               "directory")
        raise ScenarioError(f"{name}: {out} {run_dir} is {where}, and a run on its images "
                            f"writes nothing there; {fix}")
    other = linked_images(src)
    if other is not None:
        raise ScenarioError(f"{name}: its images are those of {other}; give that directory "
                            f"instead")
    if _written_scenario(src) is None or not (src / "images").is_dir():
        raise ScenarioError(f"{name}: not a directory satpose rendered into (no "
                            f"scenario.toml of satpose's beside images/); give a `satpose "
                            f"render` directory or a rendered run's")
    diff = scenario_difference(src, scn, ignore=NOT_IN_IMAGES)
    if diff is not None:
        raise ScenarioError(f"{name}: holds images of another scenario ({diff}); "
                            f"run with the scenario they were rendered with (--config "
                            f"{src / 'scenario.toml'}, then --duration / --set for the rest)")
    k = first_missing_frame(src, scn.run.n_steps)
    if k is not None:
        T, dt = scn.run.duration_s, scn.run.dt_s
        there = (f"satpose run --mode rendered --config {src / 'scenario.toml'} --duration "
                 f"{T:g} --out {src}" if (src / "estimates.csv").is_file() else
                 f"satpose render --config {src / 'scenario.toml'} --duration {T:g} "
                 f"--out {src}")
        shorter = ("run.duration_s = " if in_sweep else "--duration ") + f"{(k - 1) * dt:g}"
        fix = (f"or estimate the frames it holds with {shorter}" if k >= 2
               else "then run again")
        raise ScenarioError(f"{name}: frame {k} (t = {k * dt:g} s) is not rendered there, "
                            f"and this run needs frames 0–{scn.run.n_steps - 1}; render "
                            f"them with `{there}`, {fix}")
    if run_dir is None:
        return
    images = Path(run_dir) / "images"
    if images.exists() and not images.is_symlink():
        fix = ("remove that case's directory (its images go with it), or drop the sweep's "
               "images" if in_sweep else
               f"choose another --out for a run on the images of {src}, or leave --images out")
        raise ScenarioError(f"{name}: {run_dir} holds images of its own; {fix}")


def link_images(src: Path, run_dir: Path) -> None:
    """Make run_dir/images a link to src/images (absolute), replacing an earlier link."""
    link = run_dir / "images"
    tmp = run_dir / f".images.{os.getpid()}.link.tmp"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to((Path(src) / "images").resolve(), target_is_directory=True)
    tmp.replace(link)


def check_measurements_from(scn: Scenario, src: Path, run_dir: Path | None,
                            via: str | None = None) -> None:
    """Refuse to estimate in ``run_dir`` from the front end's output in ``src`` (``satpose
    run --measurements``) unless src is another rendered run's directory holding its
    measurements.csv and ``FRONT_END_FILES`` (glints.npz aside), of the same scenario but for
    ``NOT_IN_MEASUREMENTS`` (so the same images, front-end settings, seed and duration), and
    run_dir lies outside it and holds no images of its own (run_dir None: src alone is
    checked).  Nothing is written into src.  Raises ScenarioError naming src (``via``: how
    the run came to it, for the message; default the option) and the fix."""
    src = Path(src)
    name = f"--measurements {src}" if via is None else via
    if not src.is_dir():
        raise ScenarioError(f"{name}: no such directory; give a rendered run's directory")
    if run_dir is not None and Path(run_dir).resolve().is_relative_to(src.resolve()):
        where = "that directory" if Path(run_dir).resolve() == src.resolve() else "inside it"
        raise ScenarioError(f"{name}: the run's --out {run_dir} is {where}, and a run on its "
                            f"measurements writes nothing there; choose an --out outside it")
    there = _written_scenario(src)
    missing = [f for f in ("measurements.csv",) + FRONT_END_FILES
               if f != "glints.npz" and not (src / f).is_file()]
    if there is None or there.meta.mode != "rendered" or missing:
        why = ("no scenario.toml of satpose's" if there is None else
               f"a {there.meta.mode or 'unnamed'} run" if there.meta.mode != "rendered" else
               f"no {missing[0]}: its front end did not finish")
        raise ScenarioError(f"{name}: not a rendered run's directory ({why}); give the --out "
                            f"of a finished `satpose run --mode rendered`")
    diff = scenario_difference(src, scn, ignore=NOT_IN_MEASUREMENTS)
    if diff is not None:
        short = ("; they are estimated over their whole duration: drop --duration (`run "
                 "--images` estimates a shorter part from the images)"
                 if "run.duration_s" in diff else "")
        raise ScenarioError(f"{name}: holds the measurements of another scenario ({diff}); "
                            f"only [estimation] and [evaluation] may differ: start from "
                            f"the scenario they were made with ({src / 'scenario.toml'}), "
                            f"without --duration, --seed or a --set outside those two, and "
                            f"set estimation.… on top{short}")
    with open(src / "measurements.csv", encoding="utf-8", errors="replace") as fh:
        header = fh.readline().strip().split(",")
    if header != MEASUREMENT_COLUMNS:
        raise ScenarioError(f"{name}: {src / 'measurements.csv'} has not the columns of "
                            f"measurements.csv ({', '.join(MEASUREMENT_COLUMNS)}); re-run "
                            f"`satpose run --mode rendered --out {src}`")
    if run_dir is None:
        return
    images = Path(run_dir) / "images"
    ours = images.is_symlink() and images.resolve() == ((linked_images(src) or src)
                                                         / "images").resolve()
    if (images.exists() or images.is_symlink()) and not ours and linked_images(run_dir) is None:
        raise ScenarioError(f"{name}: {run_dir} holds images of its own (a directory, or a "
                            f"link made by hand); choose another --out for a run on the "
                            f"measurements of {src}")


def front_end_difference(fe_file: Path, scn: Scenario, made_in: Path) -> str | None:
    """A warning when the front end that made the measurements of the run ``made_in`` (its
    front_end.json, ``fe_file``: :func:`pipeline.rendered.front_end_record`) is not the one
    this scenario would run: a setting the scenario leaves at a default that has changed,
    the code, or a library's version differs; or the file records none of it (written
    before 2026-12-25).  None when they agree.  Raises RunFileError when fe_file does not
    read as JSON."""
    from pipeline.frontend.config import front_end_config
    from pipeline.io import read_json
    from pipeline.rendered import front_end_record
    there = read_json(fe_file)
    here = front_end_record(front_end_config(scn.frontend))
    if not (isinstance(there, dict) and isinstance(there.get("config"), dict)
            and isinstance(there.get("code_sha256"), str)):
        return (f"{fe_file} does not record the front end that made the measurements of "
                f"{made_in} (written before 2026-12-25): they are estimated as they are, "
                f"whatever front end made them")
    keys = sorted(k for k in set(there["config"]) | set(here["config"])
                  if there["config"].get(k) != here["config"].get(k))
    if keys:
        k = keys[0]
        more = f", and {len(keys) - 1} more" if len(keys) > 1 else ""
        return (f"the measurements of {made_in} were made with frontend.{k} = "
                f"{there['config'].get(k)!r}, this front end's is {here['config'].get(k)!r}"
                f"{more} (a default changed since): they are estimated as they are")
    if there["code_sha256"] != here["code_sha256"]:
        return (f"the measurements of {made_in} were made by another version of the code "
                f"that makes them (pipeline/frontend, the rig, the rendered loop, the PNG "
                f"reader): they are estimated as they are, not as this front end would make "
                f"them")
    libs = there.get("libraries")
    libs = libs if isinstance(libs, dict) else {}
    moved = [f"{k} {libs.get(k)} there, {v} here" for k, v in here["libraries"].items()
             if libs.get(k) != v]
    if moved:
        return (f"the measurements of {made_in} were made with other libraries "
                f"({'; '.join(moved)}): they are estimated as they are")
    return None


def read_measurements(path: Path, truth: Truth) -> list[FrameRecord]:
    """The frame records of a rendered run's measurements.csv (:func:`write_measurements`),
    one per truth frame, each at its truth time.  Raises RunFileError naming the file when
    its columns or frames are not those of a run of this truth."""
    from estimators.stereo_frame import StereoFrame
    from pipeline.io import RunFileError, read_csv
    m = read_csv(path)
    if list(m) != MEASUREMENT_COLUMNS:
        raise RunFileError(f"{path}: its columns are not those of measurements.csv "
                           f"({', '.join(MEASUREMENT_COLUMNS)}); re-run the command that "
                           f"wrote it")
    n = len(truth)
    frame = m["frame"].astype(int)
    bad = np.flatnonzero((frame < 0) | (frame >= n) | (m["frame"] != frame))
    if not len(bad):
        bad = np.flatnonzero(np.abs(m["t"] - truth.t[np.clip(frame, 0, n - 1)]) > 1e-9)
    if len(bad):
        k = int(bad[0])
        raise RunFileError(f"{path}: line {k + 2} (frame {m['frame'][k]:g}, t = {m['t'][k]:g} "
                           f"s) is no frame of this run's {n} (t = 0–{truth.t[-1]:g} s); was "
                           f"it written by the run of that directory's scenario.toml?")
    c = np.stack([m[f"cov_{a}"] for a in ("xx", "xy", "xz", "xy", "yy", "yz", "xz", "yz",
                                          "zz")], axis=-1).reshape(-1, 3, 3)
    p = np.column_stack([m["x_cam"], m["y_cam"], m["z_cam"]])
    uv_l = np.column_stack([m["u_left"], m["v_left"]])
    uv_r = np.column_stack([m["u_right"], m["v_right"]])
    order = np.argsort(frame, kind="stable")
    cuts = np.searchsorted(frame[order], np.arange(n + 1))
    records = []
    for k in range(n):
        rows = order[cuts[k]:cuts[k + 1]]
        records.append(FrameRecord(StereoFrame(float(truth.t[k]), m["id"][rows].astype(int),
                                               p[rows], c[rows]), uv_l[rows], uv_r[rows]))
    return records


def take_front_end_files(src: Path, run_dir: Path) -> None:
    """What a run in ``run_dir`` on the measurements of the rendered run ``src`` (checked by
    :func:`check_measurements_from`) takes from it beside them: ``FRONT_END_FILES`` copied,
    and run_dir/images linked to the images src's are (where they still are: the
    detections figure reads one)."""
    from pipeline.io import atomic_path
    for name in FRONT_END_FILES:
        if (src / name).is_file():
            with atomic_path(run_dir / name) as tmp:
                shutil.copyfile(src / name, tmp)
        else:                           # (glints.npz): not an earlier run's left beside these
            (run_dir / name).unlink(missing_ok=True)
    images = linked_images(src) or src
    if (images / "images" / "left").is_dir():
        link_images(images, run_dir)
    elif (run_dir / "images").is_symlink():   # an earlier run's link (checked): not these
        (run_dir / "images").unlink()


def check_target_in_front(truth: Truth) -> None:
    """ScenarioError when the target's centre is behind the cameras (or in their plane)
    at every frame: a sign slip in the chaser's orbit (ahead of the target instead of
    behind) or a camera turned away would render a whole sequence of empty images.  A
    check of the scenario's geometry before anything is rendered, not a measurement."""
    p = np.asarray(truth.p_com_cam, float)
    if len(p) and np.all(p[:, 2] <= 0.0):
        r = float(np.linalg.norm(p[0]))
        raise ScenarioError(
            f"the target is behind the cameras at every frame (at t = 0 its centre is "
            f"{r:.3g} m away, {p[0, 2]:+.3g} m along the optical axis); check orbit.chaser "
            f"against orbit.target (mean_anomaly_deg < 0 puts the chaser behind the target, "
            f"looking at it) and camera.R_cam_from_chs")


SMALL_TARGET_PX = 20.0     # a target spanning fewer pixels than this at t = 0 is warned of


def target_span_px(scn: Scenario, range_m: float) -> float:
    """How many of the camera's pixels the target's features span at ``range_m`` from the
    camera: twice their largest distance from the centre of mass over the range, times the
    focal length (the paper's, at t = 0: ~2000 px).  For a warning of a geometry that
    cannot resolve the target."""
    pos = np.array(list(scn.target.feature_positions().values()), float)
    return (2.0 * float(np.linalg.norm(pos, axis=1).max()) / max(range_m, 1e-9)
            * scn.camera.focal_px)


def write_scenario(scn: Scenario, run_dir: Path) -> None:
    write_text(run_dir / "scenario.toml", tomli_w.dumps(scenario_to_dict(scn)))


def write_truth(truth: Truth, run_dir: Path) -> None:
    write_csv(run_dir / "truth.csv", Truth.COLUMNS, truth.table())


def write_measurements(records: list[FrameRecord], run_dir: Path) -> None:
    """measurements.csv, at the digits that read back as the same doubles (%.17g), so that a
    run on it (:func:`read_measurements`) estimates what this run does."""
    rows = [r.rows(k) for k, r in enumerate(records)]
    table = np.vstack(rows) if rows else np.zeros((0, len(MEASUREMENT_COLUMNS)))
    write_csv(run_dir / "measurements.csv", MEASUREMENT_COLUMNS, table, fmt="%.17g")


def run_scenario(scn: Scenario, mode: Mode, run_dir: str | Path, *, progress: bool = True,
                 report: bool = True, source: str = "",
                 log: Callable[[str], None] = lambda s: None,
                 warn: Callable[[str], None] | None = None,
                 images_from: str | Path | None = None,
                 measurements_from: str | Path | None = None) -> dict:
    """Run one scenario end to end; returns the timing block written to timing.json.
    ``log``: progress lines; ``warn``: what the user must hear even when ``log`` is quiet
    (a finished run replaced; default ``log``).  ``images_from`` (rendered mode): estimate
    from the images of that directory (:func:`check_images_from`), which run_dir/images
    then links to; a run directory with such a link keeps taking its images from there.
    ``measurements_from`` (rendered mode): estimate from that rendered run's front-end
    output (:func:`check_measurements_from`, :func:`take_measurements`): nothing is
    rendered and the front end does not run, so only the back end and the evaluation
    differ from that run's."""
    warn = warn or log
    run_dir = Path(run_dir)
    t_start = time.perf_counter()
    if mode not in ("synthetic", "rendered"):
        raise ValueError(f"mode must be 'synthetic' or 'rendered', got {mode!r}")
    scn = resolve(scn, mode, source)
    m_src = None if measurements_from is None else Path(measurements_from).absolute()
    if m_src is not None:               # (resolve() cleared one a --config file carried)
        scn = scn.with_overrides(**{"meta.measurements_from": str(m_src)})
    from pipeline.estimation import first_defining_frame, refuse_drawn_outside_synthetic
    from pipeline.frontend.config import front_end_config
    refuse_drawn_outside_synthetic(scn, mode)      # before anything is rendered or written
    front_end_config(scn.frontend)                 # a bad [frontend] key: the same
    if mode == "synthetic" and scn.frontend:
        warn(frontend_ignored(scn))
    src = check_run_out(scn, mode, run_dir,        # a foreign --out: refused before the work
                        Path(images_from) if images_from is not None else None, m_src)
    diff = (scenario_difference(run_dir, scn) if (run_dir / "estimates.csv").is_file()
            else None)
    rng = np.random.default_rng(scn.run.seed)
    log(f"truth: {scn.run.n_steps} frames over {scn.run.duration_s:g} s")
    truth = simulate_truth(scn)
    poses = chaser_poses(truth)
    timing = {"render_s": 0.0, "front_end_s": 0.0}
    if mode == "rendered":
        check_target_in_front(truth)
    rng_m = float(np.linalg.norm(truth.p_com_cam[0]))
    span = target_span_px(scn, rng_m)
    if span < SMALL_TARGET_PX:
        warn(f"the target's features span {span:.2g} px at t = 0 ({rng_m:.3g} m away; the "
             f"paper's: ~2000 px at 9.4 m): its attitude cannot be resolved; check "
             f"orbit.chaser against orbit.target")
    if m_src is not None:               # read before anything is written, as a bad file
        records = read_measurements(m_src / "measurements.csv", truth)      # is refused
        other = front_end_difference(m_src / "front_end.json", scn, m_src)
        if other is not None:
            warn(other)
        log(f"front end: the measurements of {m_src} "
            f"({sum(len(r.frame.ids) for r in records)} points over {len(records)} frames)")
        timing = {}                     # neither rendered nor a front end: no time of theirs
    if mode == "synthetic":
        # measured before anything is written: a geometry whose cameras never see the
        # target is refused with nothing half-written
        rig = StereoRig.from_config(scn.camera)
        t0 = time.perf_counter()
        records = measure_sequence(scn, truth, rig, rng, progress=progress)
        timing["measure_s"] = time.perf_counter() - t0
        first_defining_frame(scn, [r.frame for r in records], truth)

    prepare_run_dir(run_dir, log)
    if diff is not None:                 # a finished run is replaced: say what differs
        warn(f"{run_dir}: replacing the run there, of another scenario ({diff})")
    run_dir.mkdir(parents=True, exist_ok=True)
    write_scenario(scn, run_dir)
    write_truth(truth, run_dir)

    if src is not None:                  # every frame is there (checked): nothing renders
        link_images(src, run_dir)
        log(f"images: those of {src}")
    if m_src is not None:
        take_front_end_files(m_src, run_dir)
    elif mode == "rendered":
        from pipeline.rendered import rendered_measurements
        records, render_timing = rendered_measurements(scn, truth, run_dir, rng,
                                                       progress=progress, log=log,
                                                       render=src is None)
        timing.update(render_timing)
    write_measurements(records, run_dir)

    from pipeline.estimation import run_estimation
    t0 = time.perf_counter()
    log("estimation: KF, EKF, UKF")
    # rendered mode: the back end gets no truth at all (initial state and assumed CoM come
    # from the measurements); synthetic mode uses it for the paper's initial errors and b
    run_estimation(scn, truth if mode == "synthetic" else None, [r.frame for r in records],
                   poses, run_dir, mode)
    timing["estimation_s"] = time.perf_counter() - t0
    timing["wall_s"] = time.perf_counter() - t_start
    write_json(run_dir / "timing.json", timing)

    if report:
        from pipeline.report import build_report
        log("report: metrics, figures")
        t0 = time.perf_counter()
        build_report(run_dir)
        # wall_s stays the run's, as metrics.json (written by the report) gives it
        timing["report_s"] = time.perf_counter() - t0
        write_json(run_dir / "timing.json", timing)
    return timing
