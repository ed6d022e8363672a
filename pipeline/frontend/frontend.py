"""The vision front end: two digitised images in, one :class:`StereoFrame` out.

Per stereo pair (``FrontEnd.process``):

1. detect sub-pixel corners in both images (detect.py);
2. carry every track forward with KLT (forward-backward checked, started from the rigid
   map's constant-rate prediction) and re-centre it on its corner with ``cornerSubPix``
   at full resolution; the pair must stay on its epipolar line; a mapped point that KLT
   loses (render speckle differs every frame) is re-centred from its predicted pixels;
3. fit the pose of the target-fixed rigid map with RANSAC; tracks that fail the χ² gate
   repeatedly are dropped (and their point leaves the map when it was never confirmed),
   and so are points that slide on the target (shadow corners, apparent junctions of
   edges at different depths): whose map residual's mean χ² over the last
   ``drift_window`` frames exceeds ``drift_gate``, or whose pixel residual (the corners
   against the map point's projection, the mean of the two images), averaged as a vector
   over those frames, is longer than ``drift_gate_px`` (when it is above 0; off by
   default), or whose corners drift steadily away from a fixed point, against the rest,
   faster than ``slide_rate_px`` over the last ``slide_window`` fits (off by default);
   without a fit the pose is predicted (constant rotation rate and centroid velocity) for
   up to ``max_coast_frames`` frames, and only then is a new map anchored;
4. re-identify mapped points that are not tracked from their predicted pixels, with their
   old ids, so the attitude does not drift over revolutions;
5. match the remaining corners along the epipolar lines (NCC + left-right check) into new
   tracks with new ids;
6. triangulate with a per-point σ (``StereoRig.triangulate``) and emit the points whose map
   point has been a rigid-fit inlier for ``n_confirm`` frames (``n_confirm_startup`` while
   the map is young), whose map residual is inside ``emit_gate`` this frame (and inside
   ``emit_gate_stated`` with the stated covariances alone, no map floor), whose
   mean left-right NCC over the track is at least ``emit_ncc_min``, and whose means over
   the track of the epipolar patch offset (the shift of the right patch along the
   epipolar line that best matches the left one) and of the rectified row difference
   v_left − v_right are at most ``emit_offset_max_px`` and ``emit_dv_max_px``: at an
   occlusion T-junction the two views see different points of edges at different
   depths, the vertex pair is off the epipolar line (Δv = −slope·Δd) and its disparity is
   not that of the patch around it.
   Of those, the rows whose corners lie further than ``emit_residual_max_px`` from their
   map point's projection under the frame's pose, in either image, after a small pose
   correction fitted in pixel space (``emit_residual_refit``), are held back, worst first,
   while more than ``emit_residual_keep`` are left.

Nothing here reads truth: the inputs are the images and camera.json only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from estimators.rotations import skew
from estimators.stereo_frame import StereoFrame
from pipeline.frontend.config import FrontEndConfig
from pipeline.frontend.detect import Corners, detect_corners, refine_corners, to_gray
from pipeline.frontend.rigid_map import RigidMap, floor_cov, mahalanobis2
from pipeline.frontend.stereo import (Rectifier, epipolar_offset, match_stereo, ncc_pairs,
                                      patches)
from pipeline.frontend.track import klt_track, stretch, to_uint8
from pipeline.rig import StereoRig


@dataclass(frozen=True)
class FrameObservations:
    """Pixels behind one emitted StereoFrame (for measurements.csv and evaluation).

    t : float [s]; ids : (N,) int; uv_left, uv_right : (N, 2) [px];
    sigma_px : (N,) — 1-sigma pixel noise used in the triangulation [px]
    """

    t: float
    ids: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    sigma_px: np.ndarray


@dataclass
class _Track:
    id: int
    uv_l: np.ndarray
    uv_r: np.ndarray
    sigma: float = 0.5
    missed: int = 0
    inlier_frames: int = 0
    outlier_streak: int = 0
    seen: bool = True          # refined in both images this frame
    m2_hist: list = field(default_factory=list)   # map-residual χ²(3), last drift_window
    px_hist: list = field(default_factory=list)   # pixel residual (2,) [px], last drift_window
    m2_now: float = np.inf     # map-residual χ²(3) this frame (inf: no fit this frame)
    m2_stated: float = np.inf  # ... with the stated covariances only (no map floor)
    px_now: float = np.inf     # the larger of the two images' pixel residuals this frame [px]
    rate_now_px: float = 0.0   # |slide rate| this frame [px a frame] (0: not measured)
    ncc_sum: float = 0.0       # left-right NCC summed over the frames the track was seen
    ncc_n: int = 0             # ... and those frames
    offset_sum: float = 0.0    # epipolar patch offset [rectified px] summed over those frames
    dv_sum: float = 0.0        # rectified v_left - v_right [px] summed over those frames


@dataclass
class Timing:
    """Accumulated wall time per stage [s] and frames processed."""

    frames: int = 0
    detect_s: float = 0.0
    track_s: float = 0.0
    map_s: float = 0.0
    match_s: float = 0.0
    total_s: float = 0.0
    counters: dict = field(default_factory=lambda: {"reidentified": 0, "new_tracks": 0,
                                                    "dropped_outliers": 0, "map_resets": 0,
                                                    "dropped_drifting": 0,
                                                    "dropped_sliding_px": 0,
                                                    "dropped_sliding_rate": 0, "lost_klt": 0,
                                                    "lost_refine": 0, "klt_fallback": 0,
                                                    "emit_fallback": 0, "emit_young": 0,
                                                    "held_back_residual": 0})

    def per_frame(self) -> dict[str, float]:
        n = max(self.frames, 1)
        return {k: getattr(self, k) / n for k in ("detect_s", "track_s", "map_s", "match_s",
                                                    "total_s")}


def _drift_less_shared(uv: np.ndarray, drift: np.ndarray, n_trim: int = 2,
                       trim: float = 2.5) -> np.ndarray:
    """(M, 2) [px a frame]: the drifts ``drift`` (M, 2) of tracks at pixels ``uv`` (M, 2)
    [px] less the image motion all of them share: a small rigid turn of the whole view
    moves the pixels of a distant target by a near-similarity field, t + [[a, −b], [b, a]]
    (uv − ū), fitted by least squares to 8 or more tracks and refitted ``n_trim`` times on
    those within ``trim`` × the median residual (while at least 7 are left); to 3–7, their
    median drift (t alone: with 5 or 6, the four parameters would take up a slide)."""
    if len(uv) < 8:
        return drift - np.median(drift, axis=0)
    d = uv - uv.mean(axis=0)
    A = np.zeros((len(uv), 2, 4))
    A[:, 0, 0] = A[:, 1, 1] = 1.0
    A[:, 0, 2], A[:, 0, 3] = d[:, 0], -d[:, 1]
    A[:, 1, 2], A[:, 1, 3] = d[:, 1], d[:, 0]
    use = np.ones(len(uv), bool)
    for k in range(n_trim + 1):
        x = np.linalg.lstsq(A[use].reshape(-1, 4), drift[use].reshape(-1), rcond=None)[0]
        r = drift - A @ x
        n = np.linalg.norm(r, axis=1)
        keep = n <= trim * np.median(n[use])
        if k == n_trim or keep.sum() < 7 or (keep == use).all():
            break
        use = keep
    return r


def _corrected_pose(pose: tuple[np.ndarray, np.ndarray], x: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The pose (R_cam_from_map (3, 3), t_cam (3,) [m]) after the correction x = (ω [rad],
    τ [m]) (6,) of :meth:`FrontEnd._pixel_pose_fit`, which moves a camera-frame point P to
    P + ω × P + τ (the rotation taken exactly)."""
    dR = cv2.Rodrigues(np.asarray(x[:3], float))[0]
    return dR @ pose[0], dR @ pose[1] + x[3:]


class FrontEnd:
    """Stateful front end over an image sequence (one instance per run).

    camera_json : the camera.json dict (``StereoRig.to_json``)
    config : :class:`FrontEndConfig`
    rng : generator for RANSAC (default: ``np.random.default_rng(config.seed)``)
    """

    def __init__(self, camera_json: dict, config: FrontEndConfig | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.cfg = config or FrontEndConfig()
        self.rig = StereoRig.from_json(camera_json)
        self.rect = Rectifier.from_camera_json(camera_json)
        self.rng = rng if rng is not None else np.random.default_rng(self.cfg.seed)
        # DN arrays (pipeline.sensor.read_png) are 0 .. 2^bit_depth - 1, not the dtype's max
        bits = camera_json.get("sensor", {}).get("bit_depth")
        self.full_scale = float(2**int(bits) - 1) if bits else None
        self.map = RigidMap()
        self.tracks: list[_Track] = []
        self.next_id = 0
        self.timing = Timing()
        self._prev8: tuple[np.ndarray, np.ndarray] | None = None
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        self._poses: list[tuple[int, np.ndarray, np.ndarray]] = []   # (frame, R, t) fitted
        self._frame = 0
        self._n_fits = 0               # pose fits since the map was anchored
        self._inlier_now: set[int] = set()
        # (frame, R_cam_from_map, t_cam, {id: (uv_l, uv_r)}) of the last slide_window fits
        self._slide_frames: list[tuple[int, np.ndarray, np.ndarray, dict]] = []

    # ------------------------------------------------------------------------------------
    def process(self, t: float, img_left: np.ndarray, img_right: np.ndarray
                ) -> tuple[StereoFrame, FrameObservations]:
        """One stereo pair at time t [s] -> (StereoFrame, FrameObservations)."""
        cfg, W = self.cfg, self.rig.width
        t0 = time.perf_counter()
        gl, gr = to_gray(img_left, self.full_scale), to_gray(img_right, self.full_scale)
        cl, cr = detect_corners(gl, cfg), detect_corners(gr, cfg)
        t1 = time.perf_counter()
        claimed_l, claimed_r = np.zeros(len(cl), bool), np.zeros(len(cr), bool)
        g8 = (to_uint8(gl, stretch(gl)), to_uint8(gr, stretch(gr)))
        self._track(g8, cl, cr, claimed_l, claimed_r)
        t2 = time.perf_counter()
        seen = [tr for tr in self.tracks if tr.seen]
        p, C = self._triangulate(seen)
        self._fit_map(seen, p, C)
        t3 = time.perf_counter()
        if self._pose is not None:
            self._reidentify(gl, gr, cl, cr, claimed_l, claimed_r)
        self._new_tracks(gl, gr, cl, cr, claimed_l, claimed_r)
        t4 = time.perf_counter()
        frame, obs = self._emit(t, gl, gr)
        self._prev8 = g8
        self._frame += 1
        tm = self.timing
        tm.frames += 1
        tm.detect_s += t1 - t0
        tm.track_s += t2 - t1
        tm.map_s += t3 - t2
        tm.match_s += t4 - t3
        tm.total_s += time.perf_counter() - t0
        return frame, obs

    # ------------------------------------------------------------------------------------
    def _triangulate(self, tracks: list[_Track], sigma: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) [m, cam] and covariances (N, 3, 3) [m²] of ``tracks``, with
        their corners' σ (default) or ``sigma`` (N,) [px]."""
        if not tracks:
            return np.zeros((0, 3)), np.zeros((0, 3, 3))
        uv_l = np.array([tr.uv_l for tr in tracks])
        uv_r = np.array([tr.uv_r for tr in tracks])
        if sigma is None:
            sigma = np.array([tr.sigma for tr in tracks])
        p, _ = self.rig.triangulate(uv_l, uv_r, sigma)
        return p, self._stereo_cov(p, sigma)

    def _stereo_cov(self, p_cam: np.ndarray, sigma_px: np.ndarray) -> np.ndarray:
        """(N, 3, 3) covariance [m²] of triangulated points p_cam (N, 3) [m, cam].

        The pixel errors (u_l, v_l, u_r, v_r) have σ² [[I, ρI], [ρI, I]] (σ = sigma_px (N,)
        [px], ρ = ``lr_error_correlation``: the corner bias is shared by both views); the
        linear triangulation is the least-squares solution p = A⁺ uv of the stacked
        projection Jacobian A (4, 3), so cov = A⁺ Σ A⁺ᵀ.  With ρ = 0 this is
        ``StereoRig.triangulate``'s (Σ J_cᵀ J_c / σ²)⁻¹."""
        rho = self.cfg.lr_error_correlation
        A = np.concatenate([self.rig.projection_jacobian(p_cam, "left"),
                            self.rig.projection_jacobian(p_cam, "right")], axis=1)  # (N, 4, 3)
        A_pinv = np.linalg.solve(np.einsum("nki,nkj->nij", A, A), np.swapaxes(A, 1, 2))
        S = np.eye(4) + rho * np.block([[np.zeros((2, 2)), np.eye(2)],
                                        [np.eye(2), np.zeros((2, 2))]])
        cov = np.einsum("nik,kl,njl->nij", A_pinv, S, A_pinv) * (sigma_px**2)[:, None, None]
        return 0.5 * (cov + np.swapaxes(cov, 1, 2))

    def _epipolar_ok(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        cfg, W = self.cfg, self.rig.width
        rl, rr = self.rect.rectify(uv_l, "left"), self.rect.rectify(uv_r, "right")
        d_lo, d_hi = self.rect.disparity_range_px(cfg.range_min_m, cfg.range_max_m)
        d = rl[:, 0] - rr[:, 0]
        return ((np.abs(rl[:, 1] - rr[:, 1]) <= cfg.px(cfg.epipolar_tol_px, W))
                & (d >= d_lo) & (d <= d_hi))

    def _predicted_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        """R_cam_from_map (3, 3), t_cam (3,) [m] at this frame from the last two fitted
        poses: constant rotation rate and constant velocity of the map centroid."""
        if not self._poses or self._frame - self._poses[-1][0] > self.cfg.max_coast_frames:
            return None
        if len(self._poses) == 1:
            return self._poses[-1][1:]
        (ta, Ra, tva), (tb, Rb, tvb) = self._poses[-2], self._poses[-1]
        steps = (self._frame - tb) / max(tb - ta, 1)
        if steps > self.cfg.max_coast_frames:
            return None
        dR = Rb @ Ra.T                                  # cam-frame rotation per frame step
        rv = cv2.Rodrigues(dR)[0].ravel()
        R = cv2.Rodrigues(rv * steps)[0] @ Rb
        m = self.map.centroid()
        ca, cb = Ra @ m + tva, Rb @ m + tvb             # map centroid in cam
        c = cb + (cb - ca) * steps
        return R, c - R @ m

    def _track(self, g8, cl: Corners, cr: Corners, claimed_l, claimed_r) -> None:
        """KLT from the previous pair, then re-centre on the corner at full resolution
        (``refine_corners``); a track that fails either coasts on KLT for ``max_missed``
        frames and then ends.  Detections near a tracked point are claimed (no new id)."""
        cfg, W = self.cfg, self.rig.width
        if self._prev8 is None or not self.tracks:
            for tr in self.tracks:
                tr.seen = False
            return
        half = cfg.win(cfg.klt_half_window_px, W)
        fb = cfg.px(cfg.fb_max_px, W)
        pl = np.array([tr.uv_l for tr in self.tracks])
        pr = np.array([tr.uv_r for tr in self.tracks])
        guess_l = guess_r = None
        inm = np.zeros(len(self.tracks), bool)
        pose = self._predicted_pose()
        if pose is not None:                           # KLT starts from the rigid prediction
            guess_l, guess_r = pl.copy(), pr.copy()
            ids = np.array([tr.id for tr in self.tracks])
            inm = np.array([i in self.map for i in ids], bool)
            if inm.any():
                P = self.map.points(ids[inm]) @ pose[0].T + pose[1]
                guess_l[inm] = self.rig.project(P, "left")[0]
                guess_r[inm] = self.rig.project(P, "right")[0]
        ul, okl = klt_track(self._prev8[0], g8[0], pl, half, cfg.klt_levels, fb, guess_l)
        ur, okr = klt_track(self._prev8[1], g8[1], pr, half, cfg.klt_levels, fb, guess_r)
        # KLT lost a mapped point (render speckle changes every frame): start the corner
        # refinement from the rigid map's prediction instead; it must land near it
        fall_l = ~okl & inm & cfg.klt_fallback_to_map
        fall_r = ~okr & inm & cfg.klt_fallback_to_map
        if fall_l.any() or fall_r.any():
            ul[fall_l], ur[fall_r] = guess_l[fall_l], guess_r[fall_r]
            okl, okr = okl | fall_l, okr | fall_r
        rl, rokl, sl = refine_corners(cl.ref_image, ul, cfg, cl.noise, glint=cl.glint,
                                      edge_gray=cl.edge_image)
        rr, rokr, sr = refine_corners(cr.ref_image, ur, cfg, cr.noise, glint=cr.glint,
                                      edge_gray=cr.edge_image)
        epi = self._epipolar_ok(rl, rr)
        gate = cfg.px(cfg.reid_gate_px, W)
        near = ((~fall_l | (np.linalg.norm(rl - ul, axis=1) <= gate))
                & (~fall_r | (np.linalg.norm(rr - ur, axis=1) <= gate)))
        radius = cfg.px(cfg.min_distance_px, W)
        keep = []
        for k, tr in enumerate(self.tracks):
            if not (okl[k] and okr[k]):
                self.timing.counters["lost_klt"] += 1
                continue                                    # lost by KLT: track ends
            if (fall_l[k] or fall_r[k]) and not (rokl[k] and rokr[k] and epi[k] and near[k]):
                self.timing.counters["lost_klt"] += 1
                continue                                    # ... and not found at the map's pixel
            if fall_l[k] or fall_r[k]:
                self.timing.counters["klt_fallback"] += 1
            if rokl[k] and rokr[k] and epi[k]:
                tr.uv_l, tr.uv_r = rl[k], rr[k]
                tr.sigma = float(max(sl[k], sr[k]))
                tr.missed, tr.seen = 0, True
            else:
                tr.uv_l, tr.uv_r = ul[k], ur[k]
                tr.missed += 1
                tr.seen = False
                if tr.missed > cfg.max_missed:
                    self.timing.counters["lost_refine"] += 1
                    continue
            keep.append(tr)
        self.tracks = keep
        # two tracks on one corner: keep the older id
        self.tracks.sort(key=lambda tr: tr.id)
        uniq: list[_Track] = []
        for tr in self.tracks:
            if tr.seen and any(u.seen and np.linalg.norm(u.uv_l - tr.uv_l) < 0.5 * radius
                               for u in uniq):
                continue
            uniq.append(tr)
        self.tracks = uniq
        for det, claimed, side in ((cl, claimed_l, "uv_l"), (cr, claimed_r, "uv_r")):
            if len(det) and self.tracks:
                P = np.array([getattr(tr, side) for tr in self.tracks])
                D = np.linalg.norm(det.uv[:, None, :] - P[None, :, :], axis=2)
                claimed |= D.min(axis=1) < radius

    def _fit_map(self, seen: list[_Track], p: np.ndarray, C: np.ndarray) -> None:
        """RANSAC pose of the map; the map is target-fixed and never re-anchored while a
        pose can be fitted or predicted (``max_coast_frames``)."""
        cfg, W = self.cfg, self.rig.width
        in_map = [k for k, tr in enumerate(seen) if tr.id in self.map]
        fit = None
        if len(in_map) >= 3:
            ids = np.array([seen[k].id for k in in_map])
            fit = self.map.fit(ids, p[in_map], C[in_map], self.rng, cfg.ransac_iterations,
                               cfg.chi2_gate, cfg.map_floor_m, cfg.map_floor_across(W))
        inlier = np.zeros(len(seen), bool)
        if fit is not None:
            R, tvec, inl = fit
            inlier[in_map] = inl
            self._poses = (self._poses + [(self._frame, R, tvec)])[-2:]
            self._n_fits += 1
            pose = (R, tvec)
            new_ok = True
        else:
            pose = self._predicted_pose()
            new_ok = False
            if len(self.map) < 3 or pose is None or self._n_fits < self.cfg.n_confirm:
                # the start, a map that never got going, or no pose for max_coast_frames
                if len(self.map) and self._n_fits >= self.cfg.n_confirm:
                    self.timing.counters["map_resets"] += 1     # a settled map was lost
                self.map.clear()
                self._slide_frames = []                 # poses in the old map frame
                self._poses = [(self._frame, np.eye(3), np.zeros(3))]
                self._n_fits = 0
                pose = self._poses[-1][1:]
                inlier[:] = True
                new_ok = True
        self._pose = pose
        drop = set()
        m2 = np.full(len(seen), np.inf)
        m2_stated = np.full(len(seen), np.inf)
        e_px = np.full((len(seen), 2), np.nan)
        px_now = np.full(len(seen), np.inf)
        if fit is not None:
            r, S = self.map.residual(ids, p[in_map], C[in_map], *pose)
            m2_stated[in_map] = mahalanobis2(r, S)
            m2[in_map] = mahalanobis2(r, S + floor_cov(p[in_map], cfg.map_floor_m,
                                                       cfg.map_floor_across(W)))
            if cfg.drift_gate_px > 0 or cfg.emit_residual_max_px is not None:
                mapped = [seen[k] for k in in_map]
                e_l, e_r = self._pixel_residual(mapped, pose)
                e_px[in_map] = (e_l + e_r) / 2
                if cfg.emit_residual_refit:
                    e_l, e_r = self._refit_residual(mapped, pose, e_l, e_r, inlier[in_map])
                px_now[in_map] = np.maximum(np.linalg.norm(e_l, axis=1),
                                            np.linalg.norm(e_r, axis=1))
        for tr in seen:
            tr.rate_now_px = 0.0
        if cfg.slide_rate_on and fit is not None:
            self._measure_slides([tr for k, tr in enumerate(seen)
                                  if inlier[k] and tr.id in self.map], pose)
        for k, tr in enumerate(seen):
            tr.m2_now = float(m2[k])
            tr.m2_stated = float(m2_stated[k])
            tr.px_now = float(px_now[k])
            if tr.id not in self.map:
                if new_ok and pose is not None:             # learn new points only under a fitted pose
                    self.map.add_or_update(tr.id, p[k], C[k], *pose)
                    inlier[k] = True
                continue
            if fit is None:
                continue                                     # no fit: no verdict this frame
            if inlier[k]:
                tr.m2_hist = (tr.m2_hist + [float(m2[k])])[-cfg.drift_window:]
                if cfg.drift_gate_px > 0:
                    tr.px_hist = (tr.px_hist + [e_px[k]])[-cfg.drift_window:]
                drifts = (len(tr.m2_hist) == cfg.drift_window
                          and np.mean(tr.m2_hist) > cfg.drift_gate)
                slides = (cfg.drift_gate_px > 0 and len(tr.px_hist) == cfg.drift_window
                          and np.linalg.norm(np.mean(tr.px_hist, axis=0)) > cfg.drift_gate_px)
                runs = tr.rate_now_px > cfg.slide_rate_px > 0
                if drifts or slides or runs:
                    drop.add(id(tr))                # not body-fixed (step 3 of the doc)
                    self.map.remove(tr.id)
                    inlier[k] = False
                    self.timing.counters["dropped_drifting" if drifts else
                                         "dropped_sliding_px" if slides
                                         else "dropped_sliding_rate"] += 1
                    continue
                tr.outlier_streak = 0
                tr.inlier_frames += 1
                self.map.add_or_update(tr.id, p[k], C[k], *pose)
            else:
                tr.outlier_streak += 1
                if tr.outlier_streak > cfg.max_outlier_frames or tr.inlier_frames < cfg.n_confirm:
                    drop.add(id(tr))
                    if tr.inlier_frames < cfg.n_confirm:
                        self.map.remove(tr.id)
                    self.timing.counters["dropped_outliers"] += 1
        self._inlier_now = {tr.id for k, tr in enumerate(seen) if inlier[k]} if fit else set()
        self.tracks = [tr for tr in self.tracks if id(tr) not in drop]

    def _pixel_residual(self, tracks: list[_Track], pose: tuple[np.ndarray, np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2), (N, 2) [px]: each track's left and right corners minus its map point
        projected under ``pose`` (before this frame's row is fused into it).  Their mean is
        what the drift test (``drift_gate_px``) averages:

        A point that slides over the target as it turns (an apparent junction of edges at
        different depths drifts ~0.1 px a frame at 2048²) is fused into its map point as
        it goes, so its χ² stays small under the stated covariance (2.5× wide in σ at
        2048², notes §34) while its corners run ahead of the map point in one direction;
        averaged as a vector over ``drift_window`` frames the corner noise (0.3–0.8 px)
        cancels and the run-ahead does not.  The corners carry no depth error; the
        triangulation's enters only through the map point, averaged over its rows.
        """
        P = self.map.points(np.array([tr.id for tr in tracks])) @ pose[0].T + pose[1]
        uv_l = np.array([tr.uv_l for tr in tracks])
        uv_r = np.array([tr.uv_r for tr in tracks])
        return uv_l - self.rig.project(P, "left")[0], uv_r - self.rig.project(P, "right")[0]

    def _measure_slides(self, tracks: list[_Track], pose: tuple[np.ndarray, np.ndarray]
                        ) -> None:
        """Sets ``rate_now_px`` [px a frame] of ``tracks`` (mapped, rigid-fit inliers this
        frame under the fitted ``pose``): each frame of the last ``slide_window`` with a
        fit keeps its inliers' corners and its fitted pose; now each of those poses is
        corrected in pixel space to the map as it is now (:meth:`_pixel_pose_fit`), and
        each track with a row in every one of them gets its drift (:meth:`_slide_rate`)
        less what at least 3 such tracks share (:func:`_drift_less_shared`)
        (:meth:`_relative_drifts`); the others stay 0 (not measured).  Then once more with
        the poses refitted without the tracks over 3 × the median, which would tilt them.

        The poses are refitted to the current map because the map points move as rows are
        fused into them: a pose corrected at frame k to the map of frame k is off the map of
        now by what their depth errors, turning with the view, have become since, and read
        against the map of now that reads as a drift of every track (notes §54).
        """
        cfg = self.cfg
        rows = {tr.id: (tr.uv_l, tr.uv_r) for tr in tracks}
        self._slide_frames = (self._slide_frames + [(self._frame, *pose, rows)]
                              )[-cfg.slide_window:]
        if len(self._slide_frames) < cfg.slide_window:
            return
        rel = self._relative_drifts(tracks, exclude=set())
        if rel:
            # the poses were refitted on every row, the sliding ones' too: once more
            # without the tracks that stand out, so that they do not tilt the poses
            med = float(np.median(list(rel.values())))
            out = {i for i, r in rel.items() if r > max(3.0 * med, 1e-9)}
            if out and len(rel) - len(out) >= 4:
                rel = self._relative_drifts(tracks, exclude=out) or rel
        for tr in tracks:
            tr.rate_now_px = float(rel.get(tr.id, 0.0))

    def _relative_drifts(self, tracks: list[_Track], exclude: set[int]) -> dict[int, float]:
        """{id: |drift − shared| [px a frame]} of the ``tracks`` with a row in every frame
        of the window (:meth:`_measure_slides`), the window's poses refitted in pixel space
        to the map of now on all its mapped rows but those of ``exclude``; {} with fewer
        than 3 such tracks, or a window frame left with fewer than 4 rows to refit on."""
        poses = []
        for _, R, t, kept in self._slide_frames:
            ids = np.array([i for i in kept if i in self.map and i not in exclude], dtype=int)
            if len(ids) < 4:
                return {}
            P = self.map.points(ids) @ R.T + t
            e_l = np.array([kept[i][0] for i in ids]) - self.rig.project(P, "left")[0]
            e_r = np.array([kept[i][1] for i in ids]) - self.rig.project(P, "right")[0]
            fit = self._pixel_pose_fit(ids, (R, t), e_l, e_r, np.ones(len(ids), bool))
            poses.append((R, t) if fit is None else _corrected_pose((R, t), fit[0]))
        full, drift = [], []
        for tr in tracks:
            if all(tr.id in kept for *_, kept in self._slide_frames):
                hist = [(f, *kept[tr.id], *ps)
                        for (f, _, _, kept), ps in zip(self._slide_frames, poses)]
                full.append(tr)
                drift.append(self._slide_rate(hist, self.map.points([tr.id])[0]))
        if len(full) < 3:
            return {}
        rel = np.linalg.norm(_drift_less_shared(np.array([tr.uv_l for tr in full]),
                                                np.array(drift)), axis=1)
        return {tr.id: float(r) for tr, r in zip(full, rel)}

    def _slide_rate(self, hist: list, p_map: np.ndarray) -> np.ndarray:
        """(2,) [px a frame]: the steady slide of a track against the target over ``hist``
        [(frame, uv_l (2,) [px], uv_r (2,) [px], R_cam_from_map (3, 3), t_cam (3,) [m])],
        its corners and the poses of the window's frames (:meth:`_measure_slides`): the
        least-squares fit to their pixel residuals from the map point ``p_map`` (3,) [m]
        of a correction δ [m] of that point and a drift s shared by both images,

            e_k = J_k R_k δ + s (k − k̄),   e_k = (uv_l, uv_r)_k − π(R_k p_map + t_k),

        J_k the projection's Jacobian in the left and right cameras (4 × 3), linearised
        at the map point (a few px off at most).  What the slide-rate test
        (``slide_rate_px``) bounds:

        A point that slides over the target (a cast shadow's corner, 0.25–0.4 px a frame
        at 2048², notes §53) runs away from any fixed point in one direction.  The map
        point alone is no reference: it is fused from the same rows and follows the slide,
        and its depth error, seen from a turning view, moves its projection steadily too
        (~0.1 px a frame for 1 cm at 2048² as the target tumbles at 6°/s).  δ takes that
        up, the stereo disparity pinning its depth; what is left of s is the slide and the
        drift all tracks share, which :meth:`_measure_slides` takes out.  Under 0.3 px of
        corner noise its σ is ~0.03 px a frame over 10 frames (notes §54).
        """
        n = len(hist)
        f = np.array([h[0] for h in hist], float)
        R = np.array([h[3] for h in hist])
        P = np.einsum("nij,j->ni", R, p_map) + np.array([h[4] for h in hist])
        e = np.concatenate([np.array([h[1] for h in hist]) - self.rig.project(P, "left")[0],
                            np.array([h[2] for h in hist]) - self.rig.project(P, "right")[0]],
                           axis=1)                                               # (n, 4)
        J = np.concatenate([self.rig.projection_jacobian(P, "left"),
                            self.rig.projection_jacobian(P, "right")], axis=1)   # (n, 4, 3)
        A = np.zeros((n, 4, 5))
        A[:, :, :3] = J @ R
        A[:, :, 3:] = (f - f.mean())[:, None, None] * np.vstack([np.eye(2), np.eye(2)])
        return np.linalg.lstsq(A.reshape(-1, 5), e.reshape(-1), rcond=None)[0][3:]

    def _refit_residual(self, tracks: list[_Track], pose: tuple[np.ndarray, np.ndarray],
                        e_l: np.ndarray, e_r: np.ndarray, use: np.ndarray,
                        n_trim: int = 3, trim: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_pixel_residual`'s (N, 2), (N, 2) [px] after a small pose correction
        fitted to them in pixel space, both images, over the rows ``use`` (rigid-fit
        inliers), trimmed ``n_trim`` times to the rows within ``trim`` × the median.

        The 3-D fit weighs each point by its triangulation covariance, whose depth is
        poorly known at ~10 m, and the pose it leaves moves the projections at 2048² by
        ~0.8 px (the rows' median residual falls 1.02 → 0.65 px with this correction, the
        rest mostly the map points' own error; notes §43), far above the corners' own
        0.1 px core.  Linearised: a rotation ω and a shift τ of the camera-frame point P
        move its pixel by J(P) (ω × P + τ) = J(P) (−[P×] ω + τ), J the projection's
        Jacobian in either camera; 6 unknowns, 4 equations a row.  Fewer than 4 rows to
        fit: the residuals as they were."""
        fit = self._pixel_pose_fit(np.array([tr.id for tr in tracks]), pose, e_l, e_r, use,
                                   n_trim, trim)
        if fit is None:
            return e_l, e_r
        x, A = fit
        r = np.concatenate([e_l, e_r], axis=1) - A @ x
        return r[:, :2], r[:, 2:]

    def _pixel_pose_fit(self, ids: np.ndarray, pose: tuple[np.ndarray, np.ndarray],
                        e_l: np.ndarray, e_r: np.ndarray, use: np.ndarray,
                        n_trim: int = 3, trim: float = 2.5
                        ) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`_refit_residual`'s pose correction to the map points ``ids`` (N,): x =
        (ω [rad], τ [m]) (6,) in cam and the rows' Jacobian A (N, 4, 6) [px/rad, px/m], or
        None with fewer than 4 rows to fit."""
        use = np.asarray(use, bool).copy()
        if use.sum() < 4:
            return None
        x = np.zeros(6)
        P = self.map.points(ids) @ pose[0].T + pose[1]
        G = np.concatenate([-skew(P), np.broadcast_to(np.eye(3), (len(P), 3, 3))],
                           axis=2)                               # d(P)/d(ω, τ): (N, 3, 6)
        A = np.concatenate([self.rig.projection_jacobian(P, "left") @ G,
                            self.rig.projection_jacobian(P, "right") @ G], axis=1)  # (N,4,6)
        b = np.concatenate([e_l, e_r], axis=1)                                        # (N, 4)
        for _ in range(n_trim):
            x = np.linalg.lstsq(A[use].reshape(-1, 6), b[use].reshape(-1), rcond=None)[0]
            r = b - A @ x
            n = np.maximum(np.linalg.norm(r[:, :2], axis=1), np.linalg.norm(r[:, 2:], axis=1))
            keep = use & (n <= trim * np.median(n[use]))
            if keep.sum() < 4:
                break
            use = keep
        return x, A

    def _reidentify(self, gl, gr, cl: Corners, cr: Corners, claimed_l, claimed_r) -> None:
        cfg, W = self.cfg, self.rig.width
        active = {tr.id for tr in self.tracks}
        lost = np.array([fid for fid in self.map.p_map if fid not in active], dtype=int)
        if len(lost) == 0 or len(cl) == 0 or len(cr) == 0:
            return
        R, tvec = self._pose
        P = self.map.points(lost) @ R.T + tvec
        uvl, zl = self.rig.project(P, "left")
        uvr, zr = self.rig.project(P, "right")
        vis = self.rig.in_image(uvl, zl, 2.0) & self.rig.in_image(uvr, zr, 2.0)
        gate = cfg.px(cfg.reid_gate_px, W)
        half = cfg.win(cfg.ncc_half_window_px, W)
        # the map keeps every point it ever learnt (thousands late in a 300 s run): a k-d
        # tree pre-selects the predictions that can pass the tests below (unique, and an
        # unclaimed detection within the gate in both images — claims made in the loop only
        # remove detections), with a 1e-9 margin so that it never drops one the loop's own
        # exact tests would keep; the loop then runs for those only
        kv = np.flatnonzero(vis)
        free_l, free_r = cl.uv[~claimed_l], cr.uv[~claimed_r]
        if len(kv) == 0 or len(free_l) == 0 or len(free_r) == 0:
            return
        n_near = cKDTree(uvl[kv]).query_ball_point(uvl[kv], 2 * gate * (1 - 1e-9),
                                                   return_length=True)
        kv = kv[n_near <= 1]
        kv = kv[(cKDTree(free_l).query(uvl[kv])[0] <= gate * (1 + 1e-9))
                & (cKDTree(free_r).query(uvr[kv])[0] <= gate * (1 + 1e-9))]
        for k in kv:
            # unique: no other mapped point predicted within two gates
            others = np.linalg.norm(uvl[vis] - uvl[k], axis=1)
            if np.sum(others < 2 * gate) > 1:
                continue
            dl = np.linalg.norm(cl.uv - uvl[k], axis=1)
            dr = np.linalg.norm(cr.uv - uvr[k], axis=1)
            dl[claimed_l] = np.inf
            dr[claimed_r] = np.inf
            i, j = int(np.argmin(dl)), int(np.argmin(dr))
            if dl[i] > gate or dr[j] > gate:
                continue
            if np.sum(dl < 2 * gate) > 1 or np.sum(dr < 2 * gate) > 1:
                continue                                      # ambiguous detections
            if not self._epipolar_ok(cl.uv[[i]], cr.uv[[j]])[0]:
                continue
            s = ncc_pairs(patches(gl, cl.uv[[i]], half), patches(gr, cr.uv[[j]], half))[0]
            if s < cfg.reid_ncc_min:
                continue
            claimed_l[i] = claimed_r[j] = True
            self.tracks.append(_Track(id=int(lost[k]), uv_l=cl.uv[i], uv_r=cr.uv[j],
                                      sigma=float(max(cl.sigma_px[i], cr.sigma_px[j])),
                                      inlier_frames=cfg.n_confirm, seen=False))
            self.timing.counters["reidentified"] += 1

    def _new_tracks(self, gl, gr, cl: Corners, cr: Corners, claimed_l, claimed_r) -> None:
        il, ir = np.flatnonzero(~claimed_l), np.flatnonzero(~claimed_r)
        pairs = match_stereo(self.rect, gl, gr, cl.uv[il], cr.uv[ir], self.cfg)
        for a, b in pairs:
            i, j = il[a], ir[b]
            claimed_l[i] = claimed_r[j] = True
            self.tracks.append(_Track(id=self.next_id, uv_l=cl.uv[i], uv_r=cr.uv[j],
                                      sigma=float(max(cl.sigma_px[i], cr.sigma_px[j])),
                                      seen=False))
            self.next_id += 1
            self.timing.counters["new_tracks"] += 1

    def _epipolar_offsets(self, gl: np.ndarray, gr: np.ndarray, uv_l: np.ndarray,
                          uv_r: np.ndarray) -> np.ndarray:
        """(N,) shift [rectified px] of each pair's right patch (uv_r (N, 2) [px]) along the
        epipolar line that maximises its NCC with the left patch (uv_l) —
        ``stereo.epipolar_offset``: the disparity of the structure around the corner minus
        the corner's, with the sign flipped; ≈ 0 when both views see the same corner."""
        cfg, W = self.cfg, self.rig.width
        d_r, gain = self.rect.epipolar_direction(uv_r, "right")
        s, _ = epipolar_offset(gl, gr, uv_l, uv_r, d_r, cfg.win(cfg.ncc_half_window_px, W),
                               cfg.offset_search_px, cfg.offset_step_px)
        return s * gain

    def _emit(self, t: float, gl: np.ndarray, gr: np.ndarray
              ) -> tuple[StereoFrame, FrameObservations]:
        """Points seen this frame, rigid-fit inliers for ``n_confirm`` frames (for
        ``n_confirm_startup`` while the map has had fewer than ``n_confirm`` fits), with
        a map residual χ² below ``emit_gate`` now (below ``emit_gate_stated`` without the
        map floor: the covariance the point is handed over with must hold it on its map
        point), a mean left-right NCC over the
        track's frames (gl, gr: this pair's gray images) of at least ``emit_ncc_min``, a
        mean epipolar patch offset (:meth:`_epipolar_offsets`) of at most
        ``emit_offset_max_px`` and a mean rectified row difference v_left − v_right of at
        most ``emit_dv_max_px`` in magnitude [full-resolution px, not scaled with the
        width up to 1024 px: the bound is set by the corner noise, which is not; above, by
        a depth mismatch (``FrontEndConfig.appearance_bound_px``)].  With fewer than
        ``emit_min_points`` passing, two fallbacks make them up: the confirmed rigid-fit
        inliers nearest to passing the appearance gates, then (``emit_young_fallback``)
        unconfirmed inliers that pass every other gate, longest-confirmed first."""
        cfg, W = self.cfg, self.rig.width
        seen = [tr for tr in self.tracks if tr.seen]
        if seen:
            half = cfg.win(cfg.ncc_half_window_px, W)
            uv_l = np.array([tr.uv_l for tr in seen])
            uv_r = np.array([tr.uv_r for tr in seen])
            s = ncc_pairs(patches(gl, uv_l, half), patches(gr, uv_r, half))
            off = self._epipolar_offsets(gl, gr, uv_l, uv_r)
            dv = self.rect.rectify(uv_l, "left")[:, 1] - self.rect.rectify(uv_r, "right")[:, 1]
            for tr, s_k, o_k, dv_k in zip(seen, s, off, dv):
                tr.ncc_sum += float(s_k)
                tr.offset_sum += float(o_k)
                tr.dv_sum += float(dv_k)
                tr.ncc_n += 1
        need = cfg.n_confirm if self._n_fits >= cfg.n_confirm else cfg.n_confirm_startup
        off_max = cfg.appearance_bound_px(cfg.emit_offset_max_px, W)
        dv_max = cfg.appearance_bound_px(cfg.emit_dv_max_px, W)

        def holds(tr: _Track) -> bool:
            """Seen, a rigid-fit inlier of the map now, inside both map residual gates."""
            return (tr.seen and tr.id in self._inlier_now and tr.id in self.map
                    and tr.m2_now <= cfg.emit_gate and tr.m2_stated <= cfg.emit_gate_stated)

        rigid = [tr for tr in self.tracks if holds(tr) and tr.inlier_frames >= max(need, 1)]

        def excess(tr: _Track) -> float:
            """How far the track's means miss the appearance gates [-, px] (0: passes)."""
            n = tr.ncc_n
            return max(0.0, cfg.emit_ncc_min - tr.ncc_sum / n,
                       abs(tr.offset_sum) / n - off_max, abs(tr.dv_sum) / n - dv_max)

        out = [tr for tr in rigid if excess(tr) == 0.0]
        if len(out) < cfg.emit_min_points <= len(rigid):
            # too few for an attitude: rather than a gap, make up emit_min_points with the
            # rigid-fit inliers nearest to passing the appearance gates (the back end's
            # rigid gate still tests them against its map)
            rest = sorted((tr for tr in rigid if excess(tr) > 0.0), key=excess)
            out += rest[:cfg.emit_min_points - len(out)]
            self.timing.counters["emit_fallback"] += 1
        if len(out) < cfg.emit_min_points and cfg.emit_young_fallback:
            # still too few (the confirmed points have turned out of view together): the
            # tracks not yet confirmed that are rigid-fit inliers now and pass every other
            # gate, longest-confirmed first, when they make up emit_min_points — the back
            # end then bridges on them instead of losing the frame (notes §30)
            young = sorted((tr for tr in self.tracks if holds(tr)
                            and 1 <= tr.inlier_frames < need and excess(tr) == 0.0),
                           key=lambda tr: (-tr.inlier_frames, tr.m2_now))
            if len(out) + len(young) >= cfg.emit_min_points:
                out += young[:cfg.emit_min_points - len(out)]
                self.timing.counters["emit_young"] += 1
        if cfg.emit_residual_max_px is not None:
            # rows off their map point's projection, worst first, while more than
            # emit_residual_keep are left (a sparse view keeps its points)
            gate = cfg.emit_residual_max_px
            if cfg.emit_residual_scale > 0:
                # a frame whose pose is fitted loosely (a sparse or ill-spread view) has
                # every residual wide: the gate is then that many times the frame's median
                px = np.array([tr.px_now for tr in out])
                if np.isfinite(px).any():
                    gate = max(gate, cfg.emit_residual_scale
                               * float(np.median(px[np.isfinite(px)])))
            far = sorted((tr for tr in out if tr.px_now > gate), key=lambda tr: -tr.px_now)
            held = {id(tr) for tr in far[:max(len(out) - cfg.emit_residual_keep, 0)]}
            out = [tr for tr in out if id(tr) not in held]
            self.timing.counters["held_back_residual"] += len(held)
        out.sort(key=lambda tr: tr.id)
        # the σ handed over widens with the track's drift (emit_sigma_per_rate); the front
        # end's own map and gates keep the σ as built
        sigma = np.array([np.hypot(tr.sigma, cfg.emit_sigma_per_rate * tr.rate_now_px)
                          for tr in out])
        p, C = self._triangulate(out, sigma)
        ids = np.array([tr.id for tr in out], dtype=int)
        obs = FrameObservations(t=float(t), ids=ids,
                                uv_left=np.array([tr.uv_l for tr in out]).reshape(-1, 2),
                                uv_right=np.array([tr.uv_r for tr in out]).reshape(-1, 2),
                                sigma_px=sigma)
        return StereoFrame(t=float(t), ids=ids, p_cam=p, cov_cam=C), obs
