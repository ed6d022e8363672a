"""The vision front end: two digitised images in, one :class:`StereoFrame` out.

Per stereo pair (``FrontEnd.process``):

1. detect sub-pixel corners in both images (detect.py);
2. carry every track forward with KLT (forward-backward checked) and snap it to the
   nearest fresh corner in each image; the pair must stay on its epipolar line;
3. fit the pose of the rigid map with RANSAC; tracks that fail the χ² gate repeatedly are
   dropped (and their point leaves the map when it was never confirmed);
4. re-identify mapped points that are not tracked from their predicted pixels, with their
   old ids, so the attitude does not drift over revolutions;
5. match the remaining corners along the epipolar lines (NCC + left-right check) into new
   tracks with new ids;
6. triangulate with a per-point σ (``StereoRig.triangulate``) and emit the points whose map
   point has been a rigid-fit inlier for ``n_confirm`` frames.

Nothing here reads truth: the inputs are the images and camera.json only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from estimators.stereo_frame import StereoFrame
from pipeline.frontend.config import FrontEndConfig
from pipeline.frontend.detect import Corners, detect_corners, to_gray
from pipeline.frontend.rigid_map import RigidMap
from pipeline.frontend.stereo import Rectifier, match_stereo, ncc_pairs, patches
from pipeline.frontend.track import klt_track, snap, stretch, to_uint8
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
    seen: bool = True          # snapped in both images this frame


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
                                                    "dropped_outliers": 0, "map_resets": 0})

    def per_frame(self) -> dict[str, float]:
        n = max(self.frames, 1)
        return {k: getattr(self, k) / n for k in ("detect_s", "track_s", "map_s", "match_s",
                                                    "total_s")}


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
        self.map = RigidMap()
        self.tracks: list[_Track] = []
        self.next_id = 0
        self.timing = Timing()
        self._prev8: tuple[np.ndarray, np.ndarray] | None = None
        self._pose: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------------------------
    def process(self, t: float, img_left: np.ndarray, img_right: np.ndarray
                ) -> tuple[StereoFrame, FrameObservations]:
        """One stereo pair at time t [s] -> (StereoFrame, FrameObservations)."""
        cfg, W = self.cfg, self.rig.width
        t0 = time.perf_counter()
        gl, gr = to_gray(img_left), to_gray(img_right)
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
        frame, obs = self._emit(t)
        self._prev8 = g8
        tm = self.timing
        tm.frames += 1
        tm.detect_s += t1 - t0
        tm.track_s += t2 - t1
        tm.map_s += t3 - t2
        tm.match_s += t4 - t3
        tm.total_s += time.perf_counter() - t0
        return frame, obs

    # ------------------------------------------------------------------------------------
    def _triangulate(self, tracks: list[_Track]) -> tuple[np.ndarray, np.ndarray]:
        if not tracks:
            return np.zeros((0, 3)), np.zeros((0, 3, 3))
        uv_l = np.array([tr.uv_l for tr in tracks])
        uv_r = np.array([tr.uv_r for tr in tracks])
        return self.rig.triangulate(uv_l, uv_r, np.array([tr.sigma for tr in tracks]))

    def _epipolar_ok(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        cfg, W = self.cfg, self.rig.width
        rl, rr = self.rect.rectify(uv_l, "left"), self.rect.rectify(uv_r, "right")
        d_lo, d_hi = self.rect.disparity_range_px(cfg.range_min_m, cfg.range_max_m)
        d = rl[:, 0] - rr[:, 0]
        return ((np.abs(rl[:, 1] - rr[:, 1]) <= cfg.px(cfg.epipolar_tol_px, W))
                & (d >= d_lo) & (d <= d_hi))

    def _track(self, g8, cl: Corners, cr: Corners, claimed_l, claimed_r) -> None:
        cfg, W = self.cfg, self.rig.width
        if self._prev8 is None or not self.tracks:
            for tr in self.tracks:
                tr.seen = False
            return
        half = cfg.win(cfg.klt_half_window_px, W)
        fb = cfg.px(cfg.fb_max_px, W)
        ul, okl = klt_track(self._prev8[0], g8[0], np.array([tr.uv_l for tr in self.tracks]),
                            half, cfg.klt_levels, fb)
        ur, okr = klt_track(self._prev8[1], g8[1], np.array([tr.uv_r for tr in self.tracks]),
                            half, cfg.klt_levels, fb)
        radius = cfg.px(cfg.snap_radius_px, W)
        jl = snap(ul, okl, cl.uv, claimed_l, radius)
        jr = snap(ur, okr, cr.uv, claimed_r, radius)
        keep = []
        for k, tr in enumerate(self.tracks):
            if not (okl[k] and okr[k]):
                if jl[k] >= 0:
                    claimed_l[jl[k]] = False
                if jr[k] >= 0:
                    claimed_r[jr[k]] = False
                continue                                    # lost by KLT: track ends
            both = jl[k] >= 0 and jr[k] >= 0
            if both and not self._epipolar_ok(cl.uv[[jl[k]]], cr.uv[[jr[k]]])[0]:
                claimed_l[jl[k]] = claimed_r[jr[k]] = False
                both = False
            if both:
                tr.uv_l, tr.uv_r = cl.uv[jl[k]], cr.uv[jr[k]]
                tr.sigma = float(max(cl.sigma_px[jl[k]], cr.sigma_px[jr[k]]))
                tr.missed, tr.seen = 0, True
            else:
                if jl[k] >= 0:
                    claimed_l[jl[k]] = False
                if jr[k] >= 0:
                    claimed_r[jr[k]] = False
                tr.uv_l, tr.uv_r = ul[k], ur[k]
                tr.missed += 1
                tr.seen = False
                if tr.missed > cfg.max_missed:
                    continue
            keep.append(tr)
        self.tracks = keep

    def _fit_map(self, seen: list[_Track], p: np.ndarray, C: np.ndarray) -> None:
        cfg = self.cfg
        in_map = [k for k, tr in enumerate(seen) if tr.id in self.map]
        fit = None
        if len(in_map) >= 3:
            ids = np.array([seen[k].id for k in in_map])
            fit = self.map.fit(ids, p[in_map], C[in_map], self.rng, cfg.ransac_iterations,
                               cfg.chi2_gate, cfg.map_floor_m)
        if fit is None:
            # No pose (start, or the target turned every mapped point away): re-anchor the
            # map in the current camera frame; ids continue, old points cannot be re-found.
            if len(self.map):
                self.timing.counters["map_resets"] += 1
            self.map.clear()
            R, tvec = np.eye(3), np.zeros(3)
            inlier = np.ones(len(seen), bool)
        else:
            R, tvec, inl = fit
            inlier = np.ones(len(seen), bool)
            inlier[in_map] = inl
        self._pose = (R, tvec)
        drop = set()
        for k, tr in enumerate(seen):
            if inlier[k]:
                tr.outlier_streak = 0
                if tr.id in self.map:
                    tr.inlier_frames += 1
                self.map.add_or_update(tr.id, p[k], C[k], R, tvec)
            else:
                tr.outlier_streak += 1
                if tr.outlier_streak > cfg.max_outlier_frames or tr.inlier_frames < cfg.n_confirm:
                    drop.add(id(tr))
                    if tr.inlier_frames < cfg.n_confirm:
                        self.map.remove(tr.id)
                    self.timing.counters["dropped_outliers"] += 1
        self._inlier_now = {tr.id for k, tr in enumerate(seen) if inlier[k]}
        self.tracks = [tr for tr in self.tracks if id(tr) not in drop]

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
        for k in np.flatnonzero(vis):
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

    def _emit(self, t: float) -> tuple[StereoFrame, FrameObservations]:
        cfg = self.cfg
        out = [tr for tr in self.tracks
               if tr.seen and tr.id in self._inlier_now and tr.id in self.map
               and tr.inlier_frames >= cfg.n_confirm]
        out.sort(key=lambda tr: tr.id)
        p, C = self._triangulate(out)
        ids = np.array([tr.id for tr in out], dtype=int)
        obs = FrameObservations(t=float(t), ids=ids,
                                uv_left=np.array([tr.uv_l for tr in out]).reshape(-1, 2),
                                uv_right=np.array([tr.uv_r for tr in out]).reshape(-1, 2),
                                sigma_px=np.array([tr.sigma for tr in out]))
        return StereoFrame(t=float(t), ids=ids, p_cam=p, cov_cam=C), obs
