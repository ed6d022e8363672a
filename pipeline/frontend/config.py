"""Tuning of the vision front end: one plain dataclass with documented defaults.

Pixel sizes are given for a 512 px wide image and scaled with the image width by
:meth:`FrontEndConfig.px` (the scene's angular sizes do not change with resolution:
a 6 cm panel-frame bar at 10 m is ~12 px at 512 px and ~47 px at 2048 px).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass

from scenes.config import ScenarioError

REFERENCE_WIDTH_PX = 512


@dataclass(frozen=True)
class FrontEndConfig:
    """Front-end parameters.  ``*_px`` values are at 512 px width (see :meth:`px`)."""

    # --- detection (Shi-Tomasi + cornerSubPix) ------------------------------------------
    max_corners: int = 600               # per image
    quality_level: float = 0.02          # Shi-Tomasi: fraction of the strongest response
    min_distance_px: float = 4.0         # between two corners
    block_size_px: float = 5.0           # Shi-Tomasi structure-tensor window (odd after scaling)
    subpix_half_window_px: float = 3.0   # cornerSubPix half window (scaled with the width...
    subpix_max_half_window: int = 3      # ...up to this many full-resolution px: a larger
                                         # window pulls L-corners toward their inside; on
                                         # 1024² renders a scaled 6 px window gave a median
                                         # corner error of 1.1 px, 3 px gave 0.38 px
                                         # (refine_corners converges with the scaled
                                         # window first, then settles with this one)
    subpix_max_shift_px: float = 2.0     # a tracked corner that cornerSubPix moves further
                                         # (from its KLT / map prediction) is not seen
    detect_max_shift_px: float = 3.0     # the same for a fresh Shi-Tomasi detection: its peak
                                         # lies 2-3 px inside an anti-aliased L-corner (blur,
                                         # block size, shadow lines beside the bars); 60 s 512²
                                         # run, left images: labelled lit corners found within
                                         # 1.5 px 0.19 -> 0.38 (frames 20-100), 0.22 -> 0.44
                                         # (speckled frames 245-295) with 3 instead of 2 px
    detect_merge_px: float = 1.0         # refined detections closer than this are one corner
    edge_refine: bool = True             # then intersect the edges meeting at the corner
                                         # (detect.edge_junction); sizes at 512 px width,
                                         # capped at 1024 px width (best there and at 2048²)
    edge_half_window_px: float = 6.0     # edge-fit window half size
    edge_band_px: float = 1.5            # half width of the band around each edge (+1 px)
    edge_hole_px: float = 1.5            # radius around the vertex left out (+0.5 px)
    edge_max_shift_px: float = 0.5       # a junction further from cornerSubPix is not used
                                         # (scaled with the width, twice more above 1024 px:
                                         # edge_max_shift; the refine blur grows with the
                                         # width, 2 px σ at 2048², the edge windows stop at
                                         # 1024 px).  2048² render, 0-35 s, seed 0, 2 -> 3 / 4 px:
                                         # corner RMS 0.548 -> 0.472 / 0.488 px, false rows
                                         # 1.27 -> 0.91 / 0.35 %, 14.3 -> 14.8 / 16.1
                                         # pts/frame; 1 px: 0.810 px; no edge fit: 1.023 px
    edge_agree_px: float | None = None   # opt-in, off: a corner whose junction moves more
                                         # than this (scaled as edge_max_shift: 1 px at
                                         # 2048² for 0.125) when fitted again in the
                                         # edge_check_* window (half the size, a smaller
                                         # hole) is no clean two-edge junction: not used.
                                         # 2048², 0-10 s seed 2014 / 0-5 s seed 0, 0.125:
                                         # corner RMS 0.385 / 0.424 -> 0.319 / 0.348 px,
                                         # 21.2 / 26.5 -> 21.0 / 25.3 pts/frame, false rows
                                         # 1.31 / 0.07 -> 1.27 / 0.00 %, but UKF attitude
                                         # max 0.17 / 0.17 -> 0.16 / 0.24° (x), 0.10 / 0.11
                                         # -> 0.16 / 0.20° (y); 512², 10 s: points halved
                                         # at 0.25, UKF worse at 1.0 (notes §41).  Seed
                                         # 2014 2048² 0-25 s, 0.125: 0.40 -> 0.37 px, but
                                         # the sparse phase's UKF max 0.18 / 0.17 -> 0.42 /
                                         # 0.29° (y / z), false rows 0.87 % over the run,
                                         # up to 4.1 % in a 5 s phase (§51)
    edge_check_half_window_px: float = 3.0   # the check's window (scaled as the edge_*
    edge_check_band_px: float = 1.0          # ones: at 2048² half 6, band 3, hole 1 px)
    edge_check_hole_px: float = 0.25
    detect_width_px: float = 512.0       # Shi-Tomasi runs on the image downscaled to ~this width
    detect_blur_px: float = 1.0          # Gaussian smoothing for Shi-Tomasi
    refine_blur_px: float = 0.5          # Gaussian smoothing for cornerSubPix (full resolution)
    edge_blur_px: float | None = 0.5     # ... for the edge-junction fit (None: refine_blur_px),
                                         # scaled with the width up to 1024 px only, as the
                                         # edge windows (edge_blur: 1 px σ at 2048² instead
                                         # of 2 px; the same up to 1024 px).  2048² render,
                                         # 0-7.6 s, seeds 0 / 1: corner RMS 0.425 / 0.418 ->
                                         # 0.365 / 0.390 px (window corners 0.36 -> 0.28 /
                                         # 0.30), 23.6 / 23.7 -> 22.7 / 23.0 pts/frame, false
                                         # rows 1.43 -> 1.55 / 1.47 %.  Neutral on synthetic
                                         # straight-edged squares (0.11 px either way).  The
                                         # cornerSubPix blur at 1 px too: 0.353 px, but 17.4
                                         # pts/frame (more rows dropped by the rigid map)
    roi_threshold: float = 0.02          # the target is where the image is brighter than this
                                         # (fraction of full scale) -> detect in its bounding box
    saturation: float = 0.98             # corners with > 25 % glint pixels are dropped:
    glint_max_area_px: float = 400.0     # saturated pixels of a connected saturated region of
                                         # at most this area (px² at 512 px width) are glints;
                                         # a larger one is a face driven into saturation, its
                                         # corners are real (60 s 512² run, frames 200 / 380:
                                         # 18 / 48 % of the image saturated in 6 / 5 regions
                                         # > 1000 px², elsewhere 250-400 regions of 1-4 px)
    # Per-corner noise: sigma_px^2 = (k * sigma_foerstner)^2 + floor^2 (detect.py)
    sigma_gain: float = 1.5              # k: measured on synthetic images (tests)
    sigma_floor_px: float = 0.45         # model error of cornerSubPix (not scaled with the
                                         # width): it pulls anti-aliased L-corners toward
                                         # their inside; measured on real 512² renders
                                         # (31 frames, 390 labelled points): RMS 0.31 px (u),
                                         # 0.43 px (v) per image; with lr_error_correlation
                                         # this gives chi²(3) mean 2.3, 4.6 % > 7.81 there
    lr_error_correlation: float = 0.7    # that bias is nearly the same in both images (same
                                         # view, 0.5 m apart): measured disparity error
                                         # 0.32 px RMS vs 0.45 px per image -> rho ~ 0.7;
                                         # enters the triangulated covariance (frontend.py)

    # --- stereo matching -----------------------------------------------------------------
    range_min_m: float = 5.0             # expected range -> disparity window
    range_max_m: float = 15.0
    epipolar_tol_px: float = 1.0         # |v_left - v_right| after rectification
    ncc_half_window_px: float = 4.0      # NCC patch half size
    ncc_min: float = 0.8                 # similarity threshold
    ncc_ratio: float = 0.97              # best NCC must beat the second best / ratio

    # --- tracking (pyramidal KLT, forward-backward) ------------------------------------
    klt_half_window_px: float = 7.0
    klt_levels: int = 3
    fb_max_px: float = 0.5               # forward-backward disagreement allowed
    max_coast_frames: int = 10           # frames the pose is predicted without a fit
                                         # before a new map is anchored
    klt_fallback_to_map: bool = True     # a mapped point that KLT loses is re-centred from
                                         # the rigid map's predicted pixels (within
                                         # reid_gate_px) instead of ending its track
    max_missed: int = 2                  # frames a track may coast without a detection

    # --- rigid-body map ----------------------------------------------------------------
    ransac_iterations: int = 60
    chi2_gate: float = 16.27             # chi^2(3) 99.9 %: rigid-fit residual gate
    map_floor_m: float = 0.003           # added to the residual covariance (map + pose error)
                                         # along each point's line of sight, and ...
    map_floor_across_m: float = 0.003    # ... across it, at 512 px width, scaled with the
                                         # pixel size (map_floor_across; 512²: 3 mm both
                                         # ways, as before): a corner's jump to the next
                                         # physical junction shows as pixels.  2048² render,
                                         # 3-35 s: most of the corner error is labelled tracks
                                         # whose detection steps 2-3 px (~3 mm across) onto a
                                         # neighbouring junction, for good or flipping, inside
                                         # a 3 mm floor (2.3 px there).  With 0.75 mm across,
                                         # 0-35 s, RANSAC seeds 0 / 1: false rows 3.26 / 2.63
                                         # -> 0.85 / 0.79 %, corner RMS 0.57 / 0.56 -> 0.51 /
                                         # 0.45 px, 11.8 / 11.5 -> 10.3 / 9.7 pts/frame
    n_confirm: int = 5                   # frames a new point must be an inlier before emission
                                         # (was 3). Most false rows come from short tracks
                                         # (occlusion T-junctions, shading corners): 60 s 512²
                                         # run, rows of tracks < 20 frames 11-15 % false, >= 40
                                         # frames 1.5 %. 5 with emit_gate 7.81 (3 px detection
                                         # shift): first 101 frames 0.63 -> 0.00 % false rows,
                                         # 29.7 -> 27.8 pts/frame; frames 240-300 2.1 -> 0.4 %
    n_confirm_startup: int = 1           # ...while the map itself has had fewer than n_confirm
                                         # fits (start-up, re-anchoring): inlier frames needed.
                                         # 1 emits from frame 2 (gap 2 frames, issue 5; it was
                                         # 4 with n_confirm); the back end re-frames on young
                                         # points when one of its Σf,0 points ends early
    emit_gate: float = 7.81              # χ²(3) 95 % (was 99 %, 11.34; see n_confirm: the
                                         # rows of sliding tracks sit high in the gate: false
                                         # rows' median χ² 3.7 vs 1.7 for true rows, frames
                                         # 100-250 of the 60 s run): a point is emitted only when its map
                                         # residual (with map_floor_m) is below this, tighter
                                         # than chi2_gate that keeps it in the map; rejects
                                         # the rows of a track that has begun to slide
                                         # (the frames before it is dropped)
    emit_gate_stated: float = 16.27      # χ²(3) 99.9 %: the same residual with the stated
                                         # covariances alone (the map floor left out): a
                                         # row that its own covariance cannot put on its map
                                         # point is not handed over with that covariance —
                                         # the end of a sliding track, inside the floor.
                                         # 40 s at 512², seeds 2014 / 7: false rows 1.04 /
                                         # 1.30 -> 0.99 / 1.15 %, points -1.3 %; multijitter
                                         # images 2.09 / 1.44 -> 1.61 / 1.31 %; UKF attitude
                                         # RMS 30-40 s better on all four (notes §22);
                                         # 11.34 (99 %): 1.44 % but -3.8 % points
    emit_ncc_min: float = 0.85           # mean left-right NCC of a track's patches (ncc_half_
                                         # window_px) over the frames it was seen: below it the
                                         # two views see different structure (occlusion
                                         # T-junctions of edges at different depths, speckle
                                         # on an edge): a rigid but biased disparity, 3-8 cm
                                         # off the surface. 512² 10 s run: true tracks' rows
                                         # median 0.97, the three off-surface tracks 0.71-0.85
    # Occlusion T-junctions (edges at different depths meeting in the image): the two
    # views see different points of the edges, the vertex pair triangulates 3-8 cm off the
    # surface, rigid and inside the NCC, σ and χ² gates.  Two signs of it, each a mean over
    # the frames a track was seen (the noise averages out, the bias does not); in
    # full-resolution px, NOT scaled with the width up to 1024 px (the bound is set by the
    # corner noise, which is not; scaled to 0.15 px, the 256² rendered test had frames with
    # < 3 points), scaled above (appearance_bound_px: the disparity of a 1.5 cm depth
    # mismatch at 10 m, 0.3 px at 1024², is then the larger bound; 0.6 px at 2048²).
    # 2048² render, 0-35 s, RANSAC seeds 0 / 1, 0.3 -> 0.6 px: 10.3 / 9.7 -> 14.3 / 13.7
    # pts/frame (20-30 s: 3.9 / 4.4 -> 6.4 / 7.7), false rows 0.85 / 0.79 -> 1.27 / 1.12 %,
    # no off-surface track (seed 0; 3 rows on seed 1), corner RMS 0.51 / 0.45 -> 0.55 /
    # 0.49 px; 0.45 px: 12.7 pts/frame, 1.15 %; 1.2 px: 17.5, 2.15 % (61 off-surface rows).
    # With 0.3 px the offset gate held back 34 % of the rows of tracks on lit labelled
    # corners at 15-27 s (43 % emitted, 18 % not yet confirmed).
    emit_dv_max_px: float = 0.3          # |mean rectified v_left - v_right| [px]: the vertex
                                         # slides along the front edge between the views,
                                         # Δv = -slope·Δd off the epipolar line (Δd: the
                                         # edges' disparity difference, 0.78 px for 8 cm at
                                         # 10 m; tests/test_frontend_units.py)
    emit_offset_max_px: float = 0.3      # |mean epipolar patch offset| [rectified px]
                                         # (frontend._epipolar_offsets): the shift along the
                                         # epipolar line that best aligns the right patch with
                                         # the left one is ~0 where the pair's disparity is
                                         # its patch's (edges, texture); 0.4-1.3 px per row at
                                         # the off-surface tracks of the render (an ideal
                                         # synthetic T-junction gives ~0: there the row test
                                         # acts; on the render this one removes the most).
                                         # 512² paper render, frames 0-1200 (truth in the
                                         # evaluation only; emission gates, so the same
                                         # tracks): with drift_window 10, false rows 2.98 ->
                                         # 1.81 % (0.5 / 0.5) -> 1.68 % (0.4 / 0.4), rows of
                                         # off-surface tracks 428 (73 tracks) -> 116 (16) ->
                                         # 83 (11), not-rigid rows 372 -> 336 -> 315; with
                                         # drift_window 5: 2.65 % -> 1.48 / 1.19 / 0.98 %
                                         # (0.5 / 0.4 / 0.3), 20.3 -> 18.8 / 17.9 / 16.7
                                         # pts/frame, gap 2 frames, pixel RMS 0.84 -> 0.80 px.
                                         # Both changes against the old defaults (drift_window
                                         # 10, no gates), frames 0-1500: 3.60 -> 1.42 %
                                         # (off-surface rows 589 in 96 tracks -> 96 in 16,
                                         # not rigid 635 -> 257), 21.5 -> 16.3 pts/frame,
                                         # gap 2, 2 -> 5 frames < 3 points; the speckled
                                         # 1200-1500: 5.62 -> 3.40 %, not yet 1 %
    emit_min_points: int = 3             # when fewer pass the NCC, offset and row gates, the
                                         # rigid-fit inliers nearest to passing them make up
                                         # this many (a gap is worse for the filters than a
                                         # frame with one doubtful point; 0: never)
    emit_young_fallback: bool = True     # still fewer than emit_min_points: tracks not yet
                                         # confirmed (rigid-fit inliers now, passing every
                                         # other gate) make them up, longest-confirmed first
                                         # (seed 23, 512², a 5-frame gap at 249 s: notes §30)
    offset_search_px: float = 1.5        # that offset is searched in +-this [px] ...
    offset_step_px: float = 0.25         # ... on this grid, then a parabola through the peak
    max_outlier_frames: int = 2          # consecutive rigid-fit outliers -> track dropped
    drift_window: int = 5                # frames of map residual history per point (was
                                         # 10): the rest of the false rows are sliding
                                         # (shadow) corners' first and last rows, rigid-fit
                                         # inliers until the mean over the window grows;
                                         # frames 0-600, emission gates off: not-rigid rows
                                         # 167 -> 100, all false rows 2.78 -> 2.72 % (off-
                                         # surface rows 202 -> 243: other tracks), 21.9 ->
                                         # 20.5 pts/frame; with the gates (0.3): 0-1200 0.98 %
    drift_gate: float = 4.0              # mean χ²(3) of a point's map residual over the
                                         # window above which it is not body-fixed (a shadow
                                         # corner slides as the target turns to the sun):
                                         # dropped and removed from the map
    emit_residual_max_px: float | None = 1.5  # a row whose corner lies further than this
                                         # [px of the run's images, not scaled with the
                                         # width] from its map point projected under this
                                         # frame's pose, in either image, is not handed
                                         # over this frame (the track is kept): a corner
                                         # that hops for a frame or two to a neighbour (a
                                         # cast shadow's corner, a short third edge), which
                                         # the χ² gates pass under the wide stated σ at
                                         # 2048² (notes §42, §43); None: off.  With the
                                         # refit and the keep count, against off: 2048²
                                         # 0-10 s seed 2014 rows off their track 12.9 ->
                                         # 1.1 %, points -18 %; 512² seed 7 0-200 s false
                                         # rows 1.24 -> 0.74 %, UKF max 50-200 s 1.20 ->
                                         # 1.00°, points -4.7 %; over seed 2014's whole
                                         # 300 s at 512² under four loop-closure seeds,
                                         # UKF max 1.13-2.00 -> 0.85-1.72° (its 200-300 s,
                                         # once worse, within the seeds' spread: notes
                                         # §44-§45)
    emit_residual_keep: int = 8          # ... worst first, while more than this many rows
                                         # are left to hand over
    emit_residual_refit: bool = True     # the residual after a small pose correction fitted
                                         # to the frame's rows in pixel space
                                         # (FrontEnd._refit_residual): the 3-D fit's pose
                                         # moves the rows by ~0.8 px at 2048², which a raw
                                         # gate took for hops (as much cleaned at 1.5 px
                                         # with 8 % more points kept; notes §43)
    emit_residual_scale: float = 0.0     # with the gate on: the gate is at least this many
                                         # times the median of the frame's rows' residuals
                                         # (a loosely fitted pose widens them all); 0: off
                                         # (2.6 on the raw residual: 2048² rows off their
                                         # track 3.6 %, notes §43)
    drift_gate_px: float = 0.0           # |mean over the window of the pixel residual| [px
                                         # of the run's images, not scaled with the width]
                                         # (FrontEnd._pixel_residual) above which it is not
                                         # body-fixed either; 0: off (counted as
                                         # dropped_sliding_px unless the χ² test fires too).
                                         # At 2048² the χ² above passes points that slide
                                         # ~0.1 px a frame (rows fused as they go, stated σ
                                         # 2.5× wide). At 1.5, 2048² 0-10 s: rows > 2 px off
                                         # their track 12.9 -> 1.6 %, false 1.31 -> 0.06 %,
                                         # 21.2 -> 17.9 pts/frame; but seed 7's sparse
                                         # phase at 2048²: 10.7 -> 7.7 % at 25 % fewer
                                         # points; 512² 40 s, seeds 7 / 23: 2.6 / 6.2 %
                                         # fewer points and the UKF worse (notes §39)
    slide_rate_px: float = 0.0           # |steady slide| of a mapped point against the
                                         # target [px a frame of the run's images, not
                                         # scaled with the width] (FrontEnd._measure_slides:
                                         # a drift of its corners over the last
                                         # slide_window fits away from a fixed point, fitted
                                         # with a correction of its map point, the window's
                                         # poses refitted to the map of now, less what all
                                         # tracks share) above which it is dropped and
                                         # leaves the map (dropped_sliding_rate); 0: off.
                                         # 2048², seed 2014, 0-25 s, 0.15 over 10 frames,
                                         # two renders × two RANSAC draws: false rows
                                         # 0.03-0.69 -> 0.00-0.06 %, rows off their track
                                         # 1.0-2.0 -> 0.3-0.5 %, mass centre closer, but
                                         # corner RMS -0.007 to +0.026 px, up to 10 % fewer
                                         # points, and the UKF attitude max 5-25 s on the
                                         # fixed-exposure render 0.40 / 0.18 / 0.17 ->
                                         # 0.33 / 0.71 / 0.40° (on the other x, y better,
                                         # z worse; notes §54): labelled corners drift too
                                         # (median 0.045-0.046, p95 0.16-0.19 px a frame;
                                         # false rows 0.04-0.23), and each drop ends a
                                         # mapped point
    slide_window: int = 10               # ... over this many fits (the drift's σ is ~0.1 ×
                                         # the corner noise at 10; at least 3)
    emit_sigma_per_rate: float = 0.0     # the σ a row is handed over with is
                                         # hypot(σ, this × its track's slide rate) [frames:
                                         # px of σ per px a frame]: the rate as
                                         # slide_rate_px's (the test need not be on), which
                                         # a track has while it is an inlier of each of the
                                         # last slide_window fits (else σ as built); the
                                         # front end's map and gates keep σ; 0: off.
                                         # 2048² 0-25 s, 4 on the rate's first form and 6
                                         # on this one: the same rows, the UKF worse on
                                         # both renders (x 0.40 -> 0.48° at 6; notes §54)
    reid_gate_px: float = 2.5            # predicted pixel of a mapped point -> detection
    reid_ncc_min: float = 0.8            # left-right similarity of a re-identified point
    seed: int = 0                        # RANSAC generator seed when no rng is passed

    def __post_init__(self) -> None:
        for name in ("slide_rate_px", "emit_sigma_per_rate"):
            if getattr(self, name) < 0:
                raise ValueError(f"frontend.{name} = {getattr(self, name)}: must be 0 (off) "
                                 f"or positive")
        if self.slide_rate_on and self.slide_window < 3:
            raise ValueError(f"frontend.slide_window = {self.slide_window}: the slide rate "
                             f"(frontend.slide_rate_px, frontend.emit_sigma_per_rate) is a "
                             f"drift fitted over the window and needs at least 3 frames")

    @property
    def slide_rate_on(self) -> bool:
        """Whether the front end measures each track's slide rate (``slide_rate_px`` or
        ``emit_sigma_per_rate`` above 0)."""
        return self.slide_rate_px > 0 or self.emit_sigma_per_rate > 0

    def px(self, value_px: float, width_px: int) -> float:
        """A ``*_px`` value at this image width."""
        return value_px * width_px / REFERENCE_WIDTH_PX

    def subpix_half(self, width_px: int) -> int:
        """cornerSubPix half window [full-resolution px] at this image width."""
        return min(self.win(self.subpix_half_window_px, width_px), self.subpix_max_half_window)

    def edge_windows(self, width_px: int) -> tuple[int, float, float]:
        """(half window, band, hole) [full-resolution px] of the edge-junction fit: scaled
        with the width up to 1024 px, constant above (measured on 1024² and 2048² renders:
        a larger window reaches the bars' parallel inner edges and side faces)."""
        w = min(width_px, 2 * REFERENCE_WIDTH_PX)
        return (self.win(self.edge_half_window_px, w), self.px(self.edge_band_px, w) + 1.0,
                self.px(self.edge_hole_px, w) + 0.5)

    def edge_check_windows(self, width_px: int) -> tuple[int, float, float]:
        """(half window, band, hole) [px] of the agreement check (``edge_agree_px``),
        scaled as :meth:`edge_windows`."""
        w = min(width_px, 2 * REFERENCE_WIDTH_PX)
        return (self.win(self.edge_check_half_window_px, w),
                self.px(self.edge_check_band_px, w) + 1.0,
                self.px(self.edge_check_hole_px, w) + 0.5)

    def edge_agree(self, width_px: int) -> float:
        """``edge_agree_px`` [full-resolution px] at this width (as :meth:`edge_max_shift`)."""
        return self.px(self.edge_agree_px, width_px) * _above_1024(width_px)

    def appearance_bound_px(self, value_px: float, width_px: int) -> float:
        """An emission appearance bound (emit_dv_max_px, emit_offset_max_px) [px] at this
        image width: as given up to 1024 px, scaled with the width above."""
        return value_px * _above_1024(width_px)

    def refine_blur(self, width_px: int) -> float:
        """σ [full-resolution px] of the smoothing cornerSubPix runs on (``refine_blur_px``
        scaled with the width)."""
        return self.px(self.refine_blur_px, width_px)

    def edge_blur(self, width_px: int) -> float:
        """σ [full-resolution px] of the smoothing the edge-junction fit runs on: the
        cornerSubPix one (:meth:`refine_blur`) unless ``edge_blur_px`` is set, which is
        scaled with the width up to 1024 px only, as the edge windows."""
        if self.edge_blur_px is None:
            return self.refine_blur(width_px)
        return self.px(self.edge_blur_px, min(width_px, 2 * REFERENCE_WIDTH_PX))

    def edge_max_shift(self, width_px: int) -> float:
        """How far [full-resolution px] the edge junction may lie from the cornerSubPix
        result at this image width (``edge_max_shift_px`` scaled with the width, and again
        above 1024 px)."""
        return self.px(self.edge_max_shift_px, width_px) * _above_1024(width_px)

    def map_floor_across(self, width_px: int) -> float:
        """The rigid map's floor across the line of sight [m] at this image width."""
        return self.map_floor_across_m * REFERENCE_WIDTH_PX / width_px

    def win(self, half_px: float, width_px: int) -> int:
        """Integer half window (>= 1) at this image width."""
        return max(1, int(round(self.px(half_px, width_px))))


def _above_1024(width_px: int) -> float:
    """1 up to 1024 px width, width / 1024 above."""
    return max(1.0, width_px / (2 * REFERENCE_WIDTH_PX))


def front_end_config(settings: Mapping[str, object] | None = None) -> FrontEndConfig:
    """The front end's configuration with a scenario's ``[frontend]`` table set on top of
    the defaults (``Scenario.frontend``: field name -> value, in the field's own units: most
    ``*_px`` at 512 px width, some in the run's pixels, as each field's comment says).

    A name that is no field, or a value of the wrong type (a bool for a bool field, an
    integer for an int field, a finite number for a float one), is a ScenarioError naming
    ``frontend.<name>``; a field whose None means off (``float | None``) takes a number to
    turn it on and ``false`` to turn it off (TOML has no null).  ``seed`` is refused: the
    rendered run draws the front end's randomness from ``run.seed``.  Values are checked
    by type only, not range, but for the slide rate's (``FrontEndConfig.__post_init__``:
    ``slide_rate_px`` and ``emit_sigma_per_rate`` not negative, ``slide_window`` at least 3
    frames while the rate is measured).
    """
    fields = {f.name: f for f in dataclasses.fields(FrontEndConfig)}
    given = {}
    for name, value in (settings or {}).items():
        key = f"frontend.{name}"
        if name not in fields:
            near = difflib.get_close_matches(name, list(fields), n=1)
            hint = f"did you mean {near[0]!r}? " if near else ""
            raise ScenarioError(f"{key}: no such front-end setting; {hint}the settings are "
                                f"the fields of FrontEndConfig (pipeline/frontend/config.py)")
        if name == "seed":
            raise ScenarioError(f"{key}: the rendered run seeds the front end from run.seed; "
                                f"set that instead")
        optional = str(fields[name].type).endswith(" | None")
        if optional and value is False:
            given[name] = None
            continue
        kind = str(fields[name].type).replace(" | None", "")
        if kind == "bool":
            ok = isinstance(value, bool)
        elif kind == "int":
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind == "float":
            ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
                  and math.isfinite(value))
            value = float(value) if ok else value
        else:                   # a field of another type needs its own check here
            raise TypeError(f"FrontEndConfig.{name}: {fields[name].type} is not checked")
        if not ok:
            want = {"bool": "true or false", "int": "an integer"}.get(kind, "a finite number")
            want += " (or false: off)" if optional else ""
            raise ScenarioError(f"{key} = {value!r}: must be {want} (FrontEndConfig.{name} "
                                f"is {fields[name].type}, default {fields[name].default!r})")
        given[name] = value
    try:
        return FrontEndConfig(**given)
    except ValueError as err:
        raise ScenarioError(str(err)) from None
