"""Rendered mode's measurement source: Mitsuba images -> OpenCV front end -> StereoFrames.

The front end sees only what a real camera pair would deliver: the digitised PNGs, the
calibration in camera.json and the frame times.  Truth reaches the renderer (it is the
world) and, afterwards, the evaluator; never the front end or the estimators.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline import sensor as snr
from pipeline.io import atomic_path, read_json, write_json
from pipeline.frontend import FrontEnd
from pipeline.frontend.config import front_end_config
from pipeline.frontend.detect import GLINT_CELL_PX, saturation_cells
from pipeline.progress import progress_bar
from pipeline.render_run import iter_render
from pipeline.synthetic import FrameRecord
from pipeline.truth import Truth
from scenes.config import Scenario


# the code that turns a rendered run's images into its measurements, beside pipeline/frontend
# (whose test-only image synthesis is left out): for front_end_record's digest
MEASUREMENT_CODE = ("pipeline/rendered.py", "pipeline/rig.py", "pipeline/sensor.py",
                    "estimators/stereo_frame.py")


def front_end_record(cfg) -> dict:
    """What made a run's measurements, for front_end.json: the front end's settings in full
    (``config``: the defaults with the scenario's [frontend] on top, non-finite values as
    None), a digest of the code that makes them (``code_sha256``: pipeline/frontend and
    ``MEASUREMENT_CODE``) and the versions of the libraries it calls (``libraries``).  A run
    on those measurements (``run --measurements``) compares them with its own
    (:func:`pipeline.run.front_end_difference`): a default, the code or a library may have
    changed since, which the scenario does not show."""
    import dataclasses
    import hashlib
    import cv2
    import scipy
    from pipeline.evaluate import json_safe
    root = Path(__file__).resolve().parent.parent
    files = sorted(p for p in (root / "pipeline" / "frontend").glob("*.py")
                   if p.name != "synthetic_images.py") + [root / f for f in MEASUREMENT_CODE]
    h = hashlib.sha256()
    for path in files:
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return {"config": json_safe(dataclasses.asdict(cfg)), "code_sha256": h.hexdigest(),
            "libraries": {"opencv": cv2.__version__, "numpy": np.__version__,
                          "scipy": scipy.__version__}}


def rendered_measurements(scn: Scenario, truth: Truth, run_dir: Path, rng: np.random.Generator,
                          progress: bool = True, log: Callable[[str], None] = lambda s: None,
                          render: bool = True) -> tuple[list[FrameRecord], dict]:
    """Render (resuming what is on disk; ``render`` False: the images are another
    directory's, :func:`~pipeline.render_run.iter_render`) and run the front end frame by
    frame; writes
    front_end.json (its bookkeeping) and glints.npz (where every image has glints and
    saturated faces, :func:`write_glints`).

    Returns the frame records and a timing block: render_s and front_end_s in all [s],
    s_per_stereo_pair (Mitsuba, pairs after the first, which compiles the kernels),
    first_pair_s, jit_misses_after_first_frame, frames_rendered (not resumed from disk).
    """
    run_dir = Path(run_dir)
    records: list[FrameRecord] = []
    t_front = 0.0
    rendered = []
    front_end = None
    bit_depth = scn.render.sensor.bit_depth
    glints: list[tuple[int, list[np.ndarray]]] = []   # (frame, [left, right] packed cells)
    faces: list[list[np.ndarray]] = []                 # [left, right] saturated-face cells
    clipped: list[list[float]] = []                    # [left, right] saturated fraction
    bar = progress_bar(total=len(truth), desc="render+front end", unit="pair",
                       disable=not progress)
    frames = iter_render(scn, truth, run_dir, seed=scn.run.seed, render=render)
    try:
        for f in frames:
            if not f.skipped:
                rendered.append(f)
            if front_end is None:       # camera.json exists once the first frame is written
                camera = read_json(run_dir / "camera.json")
                front_end = FrontEnd(camera, front_end_config(scn.frontend), rng=rng)
            left = snr.read_png(f.png["left"], bit_depth)
            right = snr.read_png(f.png["right"], bit_depth)
            t0 = time.perf_counter()
            frame, obs = front_end.process(f.t, left, right)
            t_front += time.perf_counter() - t0
            # the evaluation's record of saturation (not the front end's work: not timed)
            cells = [saturation_cells(img, 2.0 ** bit_depth - 1, front_end.cfg)
                     for img in (left, right)]
            glints.append((f.index, [np.packbits(g, axis=1) for g, _, _ in cells]))
            faces.append([np.packbits(a, axis=1) for _, a, _ in cells])
            clipped.append([x for _, _, x in cells])
            records.append(FrameRecord(frame, obs.uv_left, obs.uv_right))
            bar.set_postfix(points=len(frame.ids), refresh=False)   # drawn with the update
            bar.update(1)
    finally:
        frames.close()
        bar.close()
    log(f"render: {len(rendered)} pairs rendered, {len(records) - len(rendered)} resumed from "
        f"the images on disk")
    log(f"front end: {np.mean([len(r.frame.ids) for r in records]):.1f} points per frame")
    if front_end is not None and glints:
        write_glints(run_dir / "glints.npz", glints, front_end.cfg.win(GLINT_CELL_PX,
                                                                       front_end.rig.width),
                     (front_end.rig.height, front_end.rig.width), faces, clipped)
    if front_end is not None:
        # the front end's bookkeeping (tracks started, lost, re-identified, dropped, emission
        # fallbacks) and its time per stage: evaluate.compute_metrics puts them in metrics.json
        write_json(run_dir / "front_end.json",
                   {"counters": dict(front_end.timing.counters),
                    "per_pair_s": front_end.timing.per_frame(),
                    **front_end_record(front_end.cfg)})
    steady = [f.render_s for f in rendered[1:]]
    timing = {"render_s": float(sum(f.render_s for f in rendered)), "front_end_s": t_front,
              "front_end_s_per_pair": t_front / max(len(records), 1),
              "frames_rendered": len(rendered),
              "first_pair_s": rendered[0].render_s if rendered else None,
              "s_per_stereo_pair": float(np.mean(steady)) if steady else None,
              "jit_misses_after_first_frame": int(sum(f.jit_misses for f in rendered[1:])),
              "render_resolution_px": list(scn.render.resolution_px or scn.camera.resolution_px),
              "spp": scn.render.spp, "sampler": scn.render.sampler}
    return records, timing


def write_glints(path: Path, glints: list[tuple[int, list[np.ndarray]]], cell_px: int,
                 image_shape: tuple[int, int], faces: list[list[np.ndarray]] | None = None,
                 clipped: list[list[float]] | None = None) -> None:
    """glints.npz: ``frames`` (N,), ``left`` and ``right`` (N, rows, ceil(cols / 8)) uint8 —
    the :func:`~pipeline.frontend.detect.glint_cells` of each image (rows × cols cells),
    bit-packed along rows (``np.unpackbits(..., axis=-1)[..., :cols]``) — ``cell_px`` and
    ``image_shape`` (H, W) [px].  With ``faces`` (per frame, [left, right] packed cells) and
    ``clipped`` (per frame, [left, right] fractions) also ``face_left``, ``face_right`` (the
    cells of saturated faces, packed the same way) and ``saturated_fraction`` (N, 2): what
    :func:`~pipeline.frontend.detect.saturation_cells` found."""
    extra = {}
    if faces is not None:
        extra["face_left"] = np.stack([f[0] for f in faces])
        extra["face_right"] = np.stack([f[1] for f in faces])
    if clipped is not None:
        extra["saturated_fraction"] = np.array(clipped, float).reshape(-1, 2)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, frames=np.array([k for k, _ in glints], int),
                                left=np.stack([g[0] for _, g in glints]),
                                right=np.stack([g[1] for _, g in glints]),
                                cell_px=np.array(cell_px), image_shape=np.array(image_shape),
                                **extra)
