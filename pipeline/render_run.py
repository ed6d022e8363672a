"""Render a truth trajectory into the stereo image sequence of the DESIGN contracts.

``out_dir`` receives ``images/{left,right}/NNNNNN.png`` (digitised), ``NNNNNN.exr``
(linear radiance, if ``render.write_exr``), ``images/meta/NNNNNN.json`` (exposure and
timing of the frame), ``camera.json`` (the rig plus the sensor block) and ``labels.json``.
Every file is written atomically.  Re-running skips the frames whose two PNGs exist
(resumable); each frame's noise comes from its own generator seeded (seed, frame), so a
resumed sequence equals an uninterrupted one.  For the same reason the frames can be
split between processes or machines (``shard`` K/N renders the frames k with
k mod N = K − 1) writing into one directory: the union is the sequence one process would
have rendered, byte for byte.  Auto-exposure chains each frame's exposure to the last
image, so it renders in one shard only, and from the first frame.  ``start_s`` renders
only the frames from that time on (a window of the run: a lighting event at full
resolution); a later render into the same directory fills in the frames before.

:func:`iter_render` yields frame by frame (the rendered-mode run consumes PNGs as they
appear); :func:`render_sequence` drives it with a progress bar and returns the timing.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from pipeline import sensor as snr
from pipeline.io import atomic_path, read_json, write_json, write_text
from pipeline.labels import CornerLabeller, frame_to_json, model_json
from pipeline.render import TargetRenderer, jit_misses
from pipeline.truth import Truth
from scenes.config import Scenario, ScenarioError


@dataclass(frozen=True)
class RenderedFrame:
    """One stereo frame on disk.  png : {'left', 'right'} -> path; render_s : wall time of
    the Mitsuba pair [s] (0 when skipped); jit_misses : kernels compiled for this frame."""
    index: int
    t: float
    png: dict[str, Path]
    exposure_s: float
    render_s: float
    skipped: bool
    jit_misses: int
    radiance: tuple[np.ndarray, np.ndarray] | None = None   # (left, right) if kept


def frame_name(index: int) -> str:
    return f"{index:06d}"


def image_paths(out_dir: Path, index: int) -> dict[str, Path]:
    n = frame_name(index)
    return {cam: out_dir / "images" / cam / f"{n}.png" for cam in ("left", "right")}


def meta_path(out_dir: Path, index: int) -> Path:
    """The frame's images/meta JSON (exposure, render time), written after its PNGs."""
    return out_dir / "images" / "meta" / f"{frame_name(index)}.json"


def frame_on_disk(out_dir: Path, index: int) -> bool:
    """Whether frame ``index`` is rendered in out_dir: both PNGs and its metadata."""
    return (all(p.exists() for p in image_paths(out_dir, index).values())
            and meta_path(out_dir, index).exists())


def camera_json(renderer: TargetRenderer, scn: Scenario) -> dict:
    """camera.json: ``StereoRig.to_json()`` plus how to read the PNGs (sensor block)."""
    data = renderer.rig.to_json()
    s = scn.render.sensor
    data["sensor"] = {"bit_depth": s.bit_depth, "png_shift_bits": snr.png_shift(s.bit_depth),
                      "gain_e_per_dn": snr.gain_e_per_dn(s), "full_well_e": s.full_well_e,
                      "read_noise_e": s.read_noise_e, "pixel_size_um": scn.camera.pixel_size_um,
                      "render_resolution_px": [renderer.rig.width, renderer.rig.height]}
    return data


def check_shard(shard: tuple[int, int], scn: Scenario) -> None:
    """Raise ValueError unless ``shard`` (K, N) is 1 ≤ K ≤ N and the scenario's frames
    are independent of each other (no auto-exposure) when N > 1."""
    k, n = shard
    if not 1 <= k <= n:
        raise ValueError(f"shard {k}/{n}: expected K/N with 1 <= K <= N, e.g. 1/4")
    if n > 1 and scn.render.sensor.auto_exposure:
        raise ValueError(f"shard {k}/{n}: render.sensor.auto_exposure = true sets each "
                         f"frame's exposure from the previous image, so its frames cannot "
                         f"be split; render it in one process (no shard) or set "
                         f"render.sensor.auto_exposure=false")


def check_start(start_s: float, scn: Scenario) -> None:
    """Raise ValueError unless a render may begin at ``start_s`` [s]: within the run,
    and, after 0, frames independent of each other (no auto-exposure)."""
    if not 0.0 <= start_s <= scn.run.duration_s:
        raise ValueError(f"start {start_s:g} s: expected 0 <= start <= run.duration_s "
                         f"({scn.run.duration_s:g} s)")
    if start_s > 0.0 and scn.render.sensor.auto_exposure:
        raise ValueError(f"start {start_s:g} s: render.sensor.auto_exposure = true sets "
                         f"each frame's exposure from the previous image, so a render "
                         f"cannot begin after the first frame; leave the start out or set "
                         f"render.sensor.auto_exposure=false")


def in_shard(index: int, shard: tuple[int, int]) -> bool:
    """Whether frame ``index`` belongs to shard (K, N): index mod N = K − 1."""
    return index % shard[1] == shard[0] - 1


def wanted(index: int, t: float, shard: tuple[int, int], start_s: float) -> bool:
    """Whether this render is to draw frame ``index`` at t [s]: in ``shard`` and at
    t ≥ ``start_s`` (to a microsecond: t is k·dt in floating point)."""
    return in_shard(index, shard) and t >= start_s - 1e-6


def iter_render(scn: Scenario, truth: Truth, out_dir: str | Path, seed: int,
                renderer: TargetRenderer | None = None,
                keep_radiance: bool = False,
                shard: tuple[int, int] = (1, 1),
                start_s: float = 0.0,
                render: bool = True) -> Iterator[RenderedFrame]:
    """Render (or skip, if done) every truth frame of ``shard`` (:func:`in_shard`) at
    t ≥ ``start_s`` [s]; yields each frame once it is on disk (with its radiance images if
    ``keep_radiance``), and the other frames that are already on disk as skipped ones.
    ``render`` False: the images are another directory's (``satpose run --images``), and a
    frame that is not on disk is a ScenarioError, not drawn into it.

    labels.json is (re)written when the generator finishes or is closed, for the frames
    reached so far that are on disk (with several shards, the last one to finish writes
    the fullest; any later pass over the directory, e.g. the rendered run, rewrites it
    for every frame).
    """
    check_shard(shard, scn)
    check_start(start_s, scn)
    out_dir = Path(out_dir)
    renderer = renderer or TargetRenderer(scn)
    rig, cam_cfg, s_cfg = renderer.rig, scn.camera, scn.render.sensor
    write_json(out_dir / "camera.json", camera_json(renderer, scn))
    labeller = CornerLabeller(renderer.model, rig)
    ae = snr.AutoExposure(s_cfg)
    dr = renderer.dr
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    jit_misses(dr)
    exposure = s_cfg.exposure_s
    frames = []
    try:
        for k in range(len(truth)):
            paths, meta = image_paths(out_dir, k), meta_path(out_dir, k)
            done = frame_on_disk(out_dir, k)
            if not done and not wanted(k, truth.t[k], shard, start_s):
                continue                        # another shard's frame, or before the start
            if not done and not render:
                raise ScenarioError(f"{out_dir / 'images'}: frame {k} (t = {truth.t[k]:g} s) "
                                    f"is gone since the run began (it holds another "
                                    f"directory's images, which this run does not render "
                                    f"into); render it there and run again")
            lab = labeller.frame(truth.R_cam_from_body[k], truth.p_com_cam[k],
                                 truth.sun_cam[k], bool(truth.eclipse[k]))
            if done:
                exposure = read_json(meta)["exposure_s"]
                frames.append(frame_to_json(k, truth.t[k], lab, labeller.ids,
                                            exposure_s=exposure))
                yield RenderedFrame(k, float(truth.t[k]), paths, exposure, 0.0, True, 0)
                if s_cfg.auto_exposure:        # the next exposure needs this image
                    exposure = ae.next(snr.read_png(paths["left"], s_cfg.bit_depth),
                                       exposure)
                continue
            renderer.set_frame(truth.R_cam_from_body[k], truth.p_com_cam[k],
                               renderer.light_for(truth.sun_cam[k], truth.earth_cam[k],
                                                  bool(truth.eclipse[k])))
            t0 = time.perf_counter()
            radiance = renderer.render(seed=int(seed) * 1_000_003 + k)
            render_s = time.perf_counter() - t0
            misses = jit_misses(dr)
            rng = np.random.default_rng([int(seed), k])
            dn = {}
            for cam, rad in zip(("left", "right"), radiance):
                dn[cam] = snr.digitise(rad, s_cfg, cam_cfg.focal_length_mm,
                                       cam_cfg.pixel_size_um, exposure, rng)
                if scn.render.write_exr:
                    snr.write_exr(paths[cam].with_suffix(".exr"), rad)
                snr.write_png(paths[cam], dn[cam], s_cfg.bit_depth)
            write_json(meta, {"frame": k, "t_s": float(truth.t[k]), "exposure_s": exposure,
                              "render_s": render_s, "jit_misses": misses})
            frames.append(frame_to_json(k, truth.t[k], lab, labeller.ids, exposure_s=exposure))
            yield RenderedFrame(k, float(truth.t[k]), paths, exposure, render_s, False, misses,
                                radiance if keep_radiance else None)
            exposure = ae.next(dn["left"], exposure)
    finally:
        # compact (one line): ~25 kB per frame instead of ~120 kB indented
        write_text(out_dir / "labels.json",
                   json.dumps({"model": model_json(renderer.model), "frames": frames},
                              separators=(",", ":")) + "\n")


def render_sequence(scn: Scenario, truth: Truth, out_dir: str | Path, seed: int,
                    progress: bool = True, shard: tuple[int, int] = (1, 1),
                    start_s: float = 0.0) -> dict:
    """Write the whole sequence, or the frames of ``shard`` (K, N) at t ≥ ``start_s``
    [s]; returns the timing block for metrics.json.

    s_per_stereo_pair is the mean Mitsuba time of a pair after the first (compiling)
    frame; jit_misses_after_first_frame must be 0 (kernels compiled once).
    frames_skipped counts the frames of this render (shard and start) found on disk,
    frames_on_disk every frame of the sequence that is.
    """
    from pipeline.progress import progress_bar

    check_shard(shard, scn)
    check_start(start_s, scn)
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    renderer = TargetRenderer(scn)
    load_s = time.perf_counter() - t0
    rendered = []
    n_shard = sum(wanted(k, truth.t[k], shard, start_s) for k in range(len(truth)))
    on_disk = 0
    bar = progress_bar(total=n_shard, desc="render", unit="pair", disable=not progress)
    try:
        for f in iter_render(scn, truth, out_dir, seed, renderer=renderer, shard=shard,
                             start_s=start_s):
            on_disk += 1
            if not f.skipped:
                rendered.append(f)
            if wanted(f.index, f.t, shard, start_s):
                bar.update(1)
    finally:
        bar.close()
    steady = [f.render_s for f in rendered[1:]] or [f.render_s for f in rendered]
    return {"wall_s": time.perf_counter() - t_start, "scene_load_s": load_s,
            "render_s": float(sum(f.render_s for f in rendered)),
            "frames_rendered": len(rendered), "frames_skipped": n_shard - len(rendered),
            "frames_on_disk": on_disk, "frames_total": len(truth),
            "shard": f"{shard[0]}/{shard[1]}", "start_s": float(start_s),
            "first_pair_s": rendered[0].render_s if rendered else None,
            "s_per_stereo_pair": float(np.mean(steady)) if steady else None,
            "jit_misses_after_first_frame": int(sum(f.jit_misses for f in rendered[1:])),
            "resolution_px": [renderer.rig.width, renderer.rig.height],
            "spp": scn.render.spp, "sampler": scn.render.sampler}


def make_preview(scn: Scenario, truth: Truth, path: str | Path, frame: int = 0,
                 width_px: int = 960, seed: int = 0) -> dict:
    """Render one stereo pair, draw its labelled corners and write a side-by-side PNG.

    Visible corners: green circle with the id (Table 2 ids in yellow); in the image but
    hidden: small red cross.  The pair is downscaled to ``width_px`` in all.  Returns the
    render timing and the file size.
    """
    import cv2

    renderer = TargetRenderer(scn)
    s_cfg, c_cfg = scn.render.sensor, scn.camera
    renderer.set_frame(truth.R_cam_from_body[frame], truth.p_com_cam[frame],
                       renderer.light_for(truth.sun_cam[frame], truth.earth_cam[frame],
                                          bool(truth.eclipse[frame])))
    t0 = time.perf_counter()
    radiance = renderer.render(seed=seed)
    render_s = time.perf_counter() - t0
    lab = CornerLabeller(renderer.model, renderer.rig).frame(
        truth.R_cam_from_body[frame], truth.p_com_cam[frame], truth.sun_cam[frame],
        bool(truth.eclipse[frame]))
    rng = np.random.default_rng([seed, frame])
    table2 = {f.id for f in scn.target.features}
    half = width_px // 2
    scale = half / renderer.rig.width
    tiles = []
    for cam, rad in zip(("left", "right"), radiance):
        dn = snr.digitise(rad, s_cfg, c_cfg.focal_length_mm, c_cfg.pixel_size_um,
                          s_cfg.exposure_s, rng).astype(np.float64)
        img8 = np.clip(dn / (2 ** s_cfg.bit_depth - 1) * 255.0, 0, 255).astype(np.uint8)
        small = cv2.resize(img8, (half, int(round(renderer.rig.height * scale))),
                           interpolation=cv2.INTER_AREA)
        tile = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
        c = lab["cameras"][cam]
        for cid, uv, vis, inside in zip(renderer.model.corners(), c["uv_px"], c["visible"],
                                        c["in_image"]):
            p = tuple(int(round(x)) for x in (uv + 0.5) * scale - 0.5)
            if vis:
                colour = (0, 230, 255) if cid[0] in table2 else (60, 220, 60)
                cv2.circle(tile, p, 4, colour, 1, cv2.LINE_AA)
                if cid[0] in table2:
                    cv2.putText(tile, str(cid[0]), (p[0] + 5, p[1] - 5),
                                cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
            elif inside:
                cv2.drawMarker(tile, p, (40, 40, 230), cv2.MARKER_TILTED_CROSS, 5, 1)
        cv2.putText(tile, cam, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (200, 200, 200), 1,
                    cv2.LINE_AA)
        tiles.append(tile)
    with atomic_path(path) as tmp:
        cv2.imwrite(str(tmp), np.hstack(tiles), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return {"render_s": render_s, "resolution_px": [renderer.rig.width, renderer.rig.height],
            "spp": scn.render.spp, "bytes": Path(path).stat().st_size}
