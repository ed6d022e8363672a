"""Target feature-frame bookkeeping (paper sections 3.1-3.3).

Σf,0 (``feat0``) is built from three tracked points: origin p_o, x along p_o→p_x, z normal
to the plane with the third point p_p (eq. 2).  Every tracked point's coordinates in feat0
are averaged over all frames (eqs. 4-5).  When a point that defines the current frame is
lost, a new frame Σf,k is built from three other *mapped* points (eq. 10) from their
averaged feat0 coordinates, and its pose in feat0 is frozen: R_featk_from_feat0 and the
origin ρ_{f,0}^{f,k} (eqs. 11, 15).  Thereafter each frame's TRIAD of the three Σf,k points
gives R_cam_from_featk, chained to R_cam_from_feat0 = R_cam_from_featk R_featk_from_feat0.
QUEST (eqs. 6-9) uses every mapped point tracked in the frame, with the current origin.

Attitude method "rigid" (beyond the paper, for image-derived points that live a few
seconds each): R_cam_from_feat0 is the least-squares rigid fit of *all* mapped points in
view to their averaged feat0 coordinates — Wahba's problem on the vectors from the two
centroids, solved by the same QUEST (eq. 8, weights |W||V| so that Σ a W Vᵀ is the
unnormalised cross-covariance).  It needs no three particular points: no reframe chain
(the TRIAD frames are still kept, as a diagnostic), and new points are mapped with the
fit.  When fewer than three mapped points are in view, ``bridge`` maps the new ones from
the back end's prediction.  With ``reidentify`` a new id that lands on one lost mapped
point is taken for it (``canonical``, ``_reidentify_new``): an image front end re-detects
a corner under a new id each time its track breaks, and every generation of new ids,
mapped afresh, would add its own error to the map.

Feature choice: explicit ids (synthetic/paper mode) or, when None, the three tracked points
spanning the largest triangle, with the vertex whose angle is closest to 90° as origin
(eq. 3: TRIAD's error is smallest there) and the farther of the other two as the x point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
from scipy.spatial import cKDTree

from estimators.attitude import quest, quest_weights, triad
from estimators.map_adjust import Keyframe, bundle_adjust
from estimators.rotations import (dcm_from_quat, quat_from_dcm, quat_from_rotvec,
                                  rotation_from_profile, rotvec_from_quat, skew)
from estimators.stereo_frame import StereoFrame

FD_STEP_M = 1e-6          # finite-difference step for attitude sensitivities [m]
# A triangle is usable when area / (longest side)² reaches this (0.43 equilateral, 0.25 for
# a right isosceles one; 0.05 is a 1:10 sliver).  Noisy collinear points (e.g. a corner, an
# edge midpoint and the next corner) fall far below it.
MIN_TRIANGLE_SHAPE = 0.05
# Rigid fit (method "rigid"): χ²(3) 99.9 % gate on a point's residual, and a floor [m] for
# what neither covariance holds (the bias of a corner seen from another side).
RIGID_GATE = 16.27
RIGID_FLOOR_M = 0.005
# Re-identification (method "rigid"): a new id is compared with the lost mapped points when
# it has this many samples, within this χ²(3) gate
REID_SAMPLES = 5
REID_GATE = RIGID_GATE
# Loop closure (method "rigid", :meth:`FeatureFrameTracker.close_loop`).  A point is old when
# unseen for CLOSURE_GAP_S; every CLOSURE_EVERY frames the points in view (≥ REID_SAMPLES
# samples) are registered to the old ones: RANSAC over CLOSURE_TRIALS triplets of candidate
# pairs within CLOSURE_SEARCH_M, a young point an inlier when its transformed coordinates lie
# within CLOSURE_TOL_M of an old point.  Accepted: ≥ CLOSURE_MIN_INLIERS inliers and
# ≥ CLOSURE_MIN_SHARE of the points in view, a rotation ≤ CLOSURE_MAX_DEG, no rival trial
# (elsewhere, on other pairs) within CLOSURE_RIVAL inliers of it, and a correction of
# ≥ CLOSURE_MIN_MOVE_M RMS on the points in view (below it the per-point re-identification
# suffices); CLOSURE_GAIN of the correction is applied.  Values from the 300 s 512² run
# (notes §15): after the best transform the true pairs' residuals are 2–16 mm (median), the
# drift 1–4° and 20–100 mm; the gain is the one of 0.15 / 0.3 / 0.5 / 1 with the lowest
# attitude RMS there.
CLOSURE_GAP_S = 10.0
CLOSURE_EVERY = 10
CLOSURE_TRIALS = 200
CLOSURE_SEARCH_M = 0.15
CLOSURE_TOL_M = 0.012
CLOSURE_MIN_INLIERS = 6
CLOSURE_MIN_SHARE = 0.5
CLOSURE_MAX_DEG = 5.0
CLOSURE_RIVAL = 3
CLOSURE_MIN_MOVE_M = 0.01
CLOSURE_GAIN = 0.3
# Map adjustment (``map_adjust``, :mod:`estimators.map_adjust`): every ADJUST_KEYFRAME_EVERY-th
# mapped frame is kept as a keyframe; an accepted registration (of any size: no
# CLOSURE_MIN_MOVE_M) that finds new pairs of twins (_twin) has the whole map adjusted
# (ADJUST_ITERATIONS Levenberg-Marquardt steps, observation floor ADJUST_FLOOR_M, Huber
# threshold RIGID_GATE).  After it a point's drift is the rotation covariance of the keyframe
# nearest its last sample, of ADJUST_COV_KEYFRAMES keyframes spread over the record.
# Values: notes §25.
ADJUST_KEYFRAME_EVERY = 3
ADJUST_ITERATIONS = 10
ADJUST_FLOOR_M = 0.003
ADJUST_COV_KEYFRAMES = 30


def rigid_fit(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) of the least-squares rigid fit R A + t ≈ B of two (N, 3) point sets with
    weights w (N,), or None when A is nearly collinear (the rotation about the line is
    free) or B collapses onto one point: :func:`rigid_fits` on one set."""
    return rigid_fits([A], [B], None if w is None else [w])[0]


def rigid_fits(A: list[np.ndarray], B: list[np.ndarray], w: list[np.ndarray] | None = None
               ) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """:func:`rigid_fit` of many point-set pairs (A[k], B[k], w[k]) at once, each (N_k, 3).

    Wahba's problem (eq. 8) on the vectors V, W from the two weighted centroids with
    weights w |V||W|, so that the attitude profile Σ a Ŵ V̂ᵀ is the unnormalised
    cross-covariance M = Σ w W Vᵀ; its optimum R = U diag(1, 1, det U Vᵀ) Vᵀ from
    M = U S Vᵀ (``rotation_from_profile``, for all sets in one batched SVD).  None for
    a set whose V is nearly collinear (second singular value ≤ 5 % of the first) or whose
    W has fewer than two vectors of non-zero weight."""
    if not A:
        return []
    n = np.array([len(a) for a in A])
    m, width = len(A), int(n.max())
    P, Q, wt = np.zeros((m, width, 3)), np.zeros((m, width, 3)), np.zeros((m, width))
    for k in range(m):
        P[k, :n[k]], Q[k, :n[k]] = A[k], B[k]
        wt[k, :n[k]] = 1.0 if w is None else w[k]
    inside = (np.arange(width) < n[:, None])[..., None]
    ws = wt.sum(axis=1)[:, None]
    cA = np.einsum("kn,kni->ki", wt, P) / ws
    cB = np.einsum("kn,kni->ki", wt, Q) / ws
    V, W = (P - cA[:, None]) * inside, (Q - cB[:, None]) * inside
    sv = np.linalg.svd(V, compute_uv=False)
    a = wt * np.linalg.norm(V, axis=2) * np.linalg.norm(W, axis=2)
    ok = (sv[:, 1] > 0.05 * sv[:, 0]) & (np.sum(a > 0.0, axis=1) >= 2)
    R = rotation_from_profile(np.einsum("kn,kni,knj->kij", wt, W, V))
    t = cB - np.einsum("kij,kj->ki", R, cA)
    return [(R[k], t[k]) if ok[k] else None for k in range(m)]


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _fit_scatter(A: np.ndarray, B: np.ndarray, R: np.ndarray, t: np.ndarray
                 ) -> tuple[float, np.ndarray]:
    """The residual variance per axis s² [m²] of the rigid fit R A + t ≈ B of (N, 3) point
    sets (3N − 6 degrees of freedom) and, to first order, the covariance [rad²] of its
    rotation about A's centroid, (Σ [v×]ᵀ[v×])⁻¹ s² with v the points about it."""
    res = A @ R.T + t - B
    s2 = float(np.sum(res**2)) / max(1, 3 * len(A) - 6)
    S = skew(A - A.mean(axis=0))
    return s2, s2 * np.linalg.pinv(np.einsum("nji,njk->ik", S, S))


def _register(Y: np.ndarray, O: np.ndarray, rng: np.random.Generator,
              min_move_m: float = CLOSURE_MIN_MOVE_M
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The RANSAC registration of :meth:`FeatureFrameTracker.close_loop`: young points
    Y (N, 3) onto old points O (M, 3) [m].  Returns (R, t, inlier mask (N,), the old index
    of every young point's nearest neighbour (N,)) of the accepted fit, or None when a test
    of the module constants refuses it (``min_move_m``: the smallest correction, RMS over Y,
    worth applying)."""
    tree = cKDTree(O)
    cand = tree.query_ball_point(Y, CLOSURE_SEARCH_M)
    pool = [k for k, c in enumerate(cand) if c]
    if len(pool) < 3:
        return None
    hyps = []                                  # (inliers, R, t) of every scored trial
    for _ in range(CLOSURE_TRIALS):
        tri = rng.choice(pool, 3, replace=False)
        A = Y[tri]
        picks: list[int] = []
        for k in tri:                          # each pick keeps the distances to the
            c = np.asarray(cand[k])            # earlier picks (a rigid motion does)
            for a, o in zip(A, picks):
                dy = np.linalg.norm(Y[k] - a)
                c = c[np.abs(np.linalg.norm(O[c] - O[o], axis=1) - dy)
                      <= 2.0 * CLOSURE_TOL_M]
            if not len(c):
                break
            picks.append(int(c[rng.integers(len(c))]))
        if len(picks) < 3:
            continue
        B = O[picks]
        fit = rigid_fit(A, B)
        if fit is None:
            continue
        R, tv = fit
        if (_angle_deg(R) > CLOSURE_MAX_DEG
                or np.abs(A @ R.T + tv - B).max() > 2.0 * CLOSURE_TOL_M):
            continue
        d, _ = tree.query(Y @ R.T + tv)
        hyps.append((int(np.sum(d <= CLOSURE_TOL_M)), R, tv))
    if not hyps:
        return None
    hyps.sort(key=lambda h: -h[0])
    R, tv = hyps[0][1], hyps[0][2]
    for _ in range(3):                         # refit on the inliers
        d, j = tree.query(Y @ R.T + tv)
        inl = d <= CLOSURE_TOL_M
        fit = rigid_fit(Y[inl], O[j[inl]]) if inl.sum() >= 3 else None
        if fit is None:
            return None
        R, tv = fit
    d, j = tree.query(Y @ R.T + tv)
    inl = d <= CLOSURE_TOL_M
    n_in = int(inl.sum())
    if n_in < max(CLOSURE_MIN_INLIERS, CLOSURE_MIN_SHARE * len(Y)):
        return None
    if _angle_deg(R) > CLOSURE_MAX_DEG:
        return None
    moved_rms = float(np.sqrt(np.mean(np.sum((Y @ R.T + tv - Y) ** 2, axis=1))))
    if moved_rms < min_move_m:
        return None
    # a rival: a trial with nearly as many inliers that puts the young points elsewhere
    # (> tol RMS from the accepted fit) on mostly other pairs — repeated structure,
    # refuse.  Both tests: a trial is an unrefined three-point fit, so an imprecise copy
    # of the right transform (1–2° off, the same pairs) is no rival, and neither is a fit
    # onto other ids of the same corners (the old map holds several per corner).
    pairs = {(k, int(j[k])) for k in np.flatnonzero(inl)}
    for n_h, Rh, th in hyps[1:]:
        if n_h < n_in - CLOSURE_RIVAL + 1:
            break
        Yh = Y @ Rh.T + th
        if np.sqrt(np.mean(np.sum((Yh - (Y @ R.T + tv)) ** 2, axis=1))) <= CLOSURE_TOL_M:
            continue
        dh, jh = tree.query(Yh)
        own = [(k, int(jh[k])) for k in np.flatnonzero(dh <= CLOSURE_TOL_M)]
        if sum(pr in pairs for pr in own) < 0.5 * len(own):
            return None
    return R, tv, inl, j


@dataclass
class _Mapped:
    """Running mean and scatter (Welford) of one point's feat0 coordinates [m]."""

    n: int = 0
    mean: np.ndarray = field(default_factory=lambda: np.zeros(3))
    m2: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    restart: bool = False      # the next sample starts the average again (_restart_map)
    t_last: float = -np.inf    # time of the last sample [s]
    t_first: float = np.inf    # time of the first sample [s]
    # covariance [rad², feat0 axes] of the rotation, against Σf,0, of the map frame the point
    # was first mapped in ("rigid": FeatureFrameTracker.map_drift_cov); 0 in Σf,0's frame
    drift: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def add(self, x: np.ndarray, t: float, drift: np.ndarray | None = None) -> None:
        """One sample x (3,) [m] at t [s]; ``drift`` sets :attr:`drift` on the first."""
        self.t_last = float(t)
        if self.restart:
            self.n, self.mean, self.m2, self.restart = 0, np.zeros(3), np.zeros((3, 3)), False
        if self.n == 0:
            self.t_first = float(t)
            if drift is not None:
                self.drift = np.asarray(drift, float)
        self.n += 1
        d = x - self.mean
        self.mean = self.mean + d / self.n
        self.m2 = self.m2 + np.outer(d, x - self.mean)

    def cov_of_mean(self) -> np.ndarray:
        """(3, 3) covariance of the averaged coordinates [m²] (sample scatter / n)."""
        if self.n < 2:
            return np.full((3, 3), np.nan)
        return self.m2 / (self.n - 1) / self.n

    def move(self, R: np.ndarray, t: np.ndarray) -> None:
        """Apply the rigid transform X -> R X + t to the mean and its scatter."""
        self.mean = R @ self.mean + t
        self.m2 = R @ self.m2 @ R.T
        self.drift = R @ self.drift @ R.T


@dataclass(frozen=True)
class LoopClosure:
    """A loop closed by :meth:`FeatureFrameTracker.close_loop`: the recently seen part of
    the map moved by X -> R X + t (R (3, 3), t (3,) [m]) onto the old part; n_inliers of
    n_young points in view matched; cov_theta (3, 3) [rad²] and cov_t (3, 3) [m²] the
    registration's first-order covariance (residual scatter) about ``centroid`` (3,) [m],
    the matched points' centroid before the move; n_moved: how many points moved."""

    t_s: float
    R: np.ndarray
    t: np.ndarray
    n_inliers: int
    n_young: int
    n_old: int
    cov_theta: np.ndarray
    cov_t: np.ndarray
    centroid: np.ndarray
    n_moved: int
    # map_adjust: the move of the whole map (every adjusted point), X -> R_map X + t_map,
    # which the mass centre, a point of the whole body, follows (None: R, t)
    R_map: np.ndarray | None = None
    t_map: np.ndarray | None = None

    @property
    def angle_deg(self) -> float:
        """[deg] the angle of R: how far the points in view turned."""
        return _angle_deg(self.R)

    def to_json(self) -> dict:
        return {"t": self.t_s, "angle_deg": self.angle_deg,
                "shift_m": [float(v) for v in self.t],
                "inliers": self.n_inliers, "in_view": self.n_young, "old": self.n_old,
                "moved": self.n_moved,
                "sigma_deg": float(np.degrees(np.sqrt(np.trace(self.cov_theta) / 3.0)))}


@dataclass(frozen=True)
class FrameDefinition:
    """Σf,k: its three ids (origin, x point, plane point) and its frozen pose in feat0.

    R_featk_from_feat0 : (3, 3); origin_feat0 : (3,) — ρ_{f,0}^{f,k} [m]; t : build time [s]
    chain_cov : (3, 3) [rad²] — covariance of the frozen error δ of this frame's chain to
        Σf,0 (R_cam_from_feat0 measured = true · exp([δ×]), δ in feat0 axes): zero for Σf,0;
        for a re-established frame the error of eq. (10) from its three points' averaged
        coordinates (their scatter / n, a single sample counting as exact), plus the
        previous frame's (its points were mapped under that frame: an upper bound)
    origin_cov : (3, 3) [m²] — covariance of the frozen origin's error η_o (the averaged
        coordinates of the origin point when the frame was built, eq. 15), plus what the
        previous frame's pose error (δ, η_o) gives it through its lever arm; zero for Σf,0
    chain_origin_cov : (3, 3) [rad·m] — Cov(δ, η_o) (δ depends on the origin point too;
        both carry the previous frame's error)
    """

    k: int
    ids: tuple[int, int, int]
    R_featk_from_feat0: np.ndarray
    origin_feat0: np.ndarray
    t: float
    chain_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    origin_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    chain_origin_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def consider_cov(self) -> np.ndarray:
        """(6, 6) covariance of the frame's frozen pose error (δ [rad], η_o [m])."""
        return np.block([[self.chain_cov, self.chain_origin_cov],
                         [self.chain_origin_cov.T, self.origin_cov]])


@dataclass(frozen=True)
class AttitudeMeasurement:
    """One frame's measured target attitude relative to the camera.

    R_cam_from_feat0_triad, R_cam_from_feat0_quest, R_cam_from_feat0_rigid : (3, 3), each
        None when unavailable (TRIAD: the frame chain is broken; QUEST: < 2 vectors;
        rigid: < 3 mapped points spanning a plane)
    origin_cam : (3,) — the feat0 origin in cam [m] (from the attitude that maps points)
    used_ids : (M,) — mapped ids tracked in this frame (QUEST / rigid / KF use them)
    """

    t: float
    frame_k: int
    R_cam_from_feat0_triad: np.ndarray | None
    R_cam_from_feat0_quest: np.ndarray | None
    origin_cam: np.ndarray
    used_ids: np.ndarray
    R_cam_from_feat0_rigid: np.ndarray | None = None

    def R(self, method: str) -> np.ndarray | None:
        return {"triad": self.R_cam_from_feat0_triad, "quest": self.R_cam_from_feat0_quest,
                "rigid": self.R_cam_from_feat0_rigid}[method]


def largest_triangle(ids: np.ndarray, pts: np.ndarray) -> tuple[int, int, int] | None:
    """(origin, x point, plane point) of the largest-area triangle of pts (N, 3), or None."""
    if len(ids) < 3:
        return None
    tri = np.array(list(combinations(range(len(ids)), 3)))
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest = np.max(np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - a, axis=1),
                               np.linalg.norm(c - b, axis=1)]), axis=0)
    area = np.where(area >= MIN_TRIANGLE_SHAPE * longest**2, area, 0.0)
    best = int(np.argmax(area))
    if area[best] <= 0.0:
        return None
    i = tri[best]
    P = pts[i]

    def cos_at(k):
        u, v = P[(k + 1) % 3] - P[k], P[(k + 2) % 3] - P[k]
        return abs(u @ v) / (np.linalg.norm(u) * np.linalg.norm(v))
    o = min(range(3), key=cos_at)
    others = [(o + 1) % 3, (o + 2) % 3]
    others.sort(key=lambda k: -np.linalg.norm(P[k] - P[o]))
    return int(ids[i[o]]), int(ids[i[others[0]]]), int(ids[i[others[1]]])


class FeatureFrameTracker:
    """Builds, maps and re-establishes the target feature frame frame by frame.

    initial_ids : (origin, x, plane) ids for Σf,0 or None (largest triangle of the first
        frame with START_POINTS points, or with three after START_WAIT_FRAMES such frames)
    reframe_ids : ids for the first re-established frame or None (largest triangle)
    min_samples : how many averaged samples a point needs to help define a new frame
    remap_after_reframe : methods "triad"/"quest": restart the averages at a reframe
        (:meth:`_restart_map`)
    """

    # Σf,0 on the largest triangle waits for a frame with this many points, for at most
    # START_WAIT_FRAMES frames with three or more: a map of three points deadlocks when
    # one flickers out on the next frame — two mapped points hold no fit, and no fit maps
    # the others (a 3 s run at 256², its first frame with 3 points, never measured again)
    START_POINTS = 5
    START_WAIT_FRAMES = 10

    def __init__(self, initial_ids: tuple[int, int, int] | None = None,
                 reframe_ids: tuple[int, int, int] | None = None, min_samples: int = 3,
                 method: str = "triad", reidentify: bool = False,
                 remap_after_reframe: bool = True, map_adjust: bool = False,
                 closure_seed: int = 0):
        if method not in ("triad", "quest", "rigid"):
            raise ValueError(f"method must be 'triad', 'quest' or 'rigid', got {method!r}")
        if reidentify and method != "rigid":
            # TRIAD/QUEST map inside process(), before the caller has read the coordinates
            raise ValueError("reidentify needs method 'rigid'")
        if map_adjust and method != "rigid":
            raise ValueError("map_adjust needs method 'rigid'")
        self.method = method        # "rigid": the rigid fit maps points (else TRIAD does)
        self.initial_ids = None if initial_ids is None else tuple(int(i) for i in initial_ids)
        self.reframe_ids = None if reframe_ids is None else tuple(int(i) for i in reframe_ids)
        self.min_samples = min_samples
        self.points: dict[int, _Mapped] = {}
        self.frames: list[FrameDefinition] = []
        self.centroid0_feat0: np.ndarray | None = None   # mapped centroid when feat0 is built
        self.bridged: set[int] = set()      # ids whose coordinates came from ``bridge``
        self._pending = None                # the last frame's samples until map_pending
        self.bridges: list[dict] = []       # one entry per gap: t, ids
        self.reidentify = reidentify        # a new id on a lost mapped point takes its id
        self.alias: dict[int, int] = {}     # new id -> the mapped id it was found to be
        self.handed_in: dict[int, int] = {}  # last canonical(): its id -> the id handed in
        # TRIAD/QUEST: a reframe restarts the averages in the new chain's frame
        # (:meth:`_restart_map`); False averages across reframes (eq. 5 over all frames)
        self.remap_after_reframe = remap_after_reframe
        self._restarted_now = False         # _restart_map ran on the frame being processed
        self.closures: list[LoopClosure] = []   # close_loop's accepted closures
        self._frames_since_closure_try = 0
        # the loop closure's RANSAC draws: a run is reproducible, and another seed on the
        # same measurements shows how far the registrations' chance alone moves its figures
        self._rng = np.random.default_rng(closure_seed)
        self._last_mapped: tuple[set[int], float] | None = None   # map_pending's inliers, t
        # the weights of the last gated rigid fit (_rigid_gated), read by _rigid for the same
        # frame (the fit's refits and ``sensitivity``)
        self._fit_w: dict[int, float] | None = None
        # map adjustment at loop closures (:meth:`_twin`, :meth:`_adjust`; map_adjust.py)
        self.map_adjust = map_adjust
        self.keyframes: list[Keyframe] = []
        self._mapped_frames = 0             # frames mapped since the first (keyframe choice)
        self._start_waited = 0              # frames with ≥ 3 points before Σf,0 (_build_feat0)
        self.adjustments: list[dict] = []   # one entry per adjustment (feature_map.json)
        self.twins: dict[tuple[int, int], float] = {}   # (young, old) id -> σ [m] (_twin)

    # --- queries ----------------------------------------------------------------------------
    @property
    def current(self) -> FrameDefinition | None:
        return self.frames[-1] if self.frames else None

    def coords(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """Averaged feat0 coordinates (N, 3) [m] and their covariances (N, 3, 3) [m²]."""
        X = np.array([self.points[int(i)].mean for i in ids]).reshape(-1, 3)
        C = np.array([self.points[int(i)].cov_of_mean() for i in ids]).reshape(-1, 3, 3)
        return X, C

    def map_drift_cov(self, ids) -> np.ndarray:
        """(3, 3) [rad², feat0 axes] covariance of the rotation error, against Σf,0, of the
        map frame that a rigid fit of ``ids`` measures in: the mean of their
        :attr:`_Mapped.drift`, weighted as this frame's fit weighed them (equal weights
        without a fit).

        Why ("rigid" mode): a point first mapped at t₁ takes the filter's attitude then, so
        its coordinates carry that attitude's error against Σf,0 for good; once the points
        of Σf,0's frame are out of view, the fit measures in a map frame turned by the
        errors of its points' mapping times, and no later measurement reveals it — the
        same kind of bias as a re-established frame's (chain_cov).  A point's drift is set
        at its first sample (:meth:`map_pending`): the map drift of the fit it was mapped
        under plus the filter's attitude covariance then; the points of the first frame
        have none.  Every point's share is taken at full correlation (one common rotation
        of the map frame), so that many points do not average it away."""
        ids = [int(i) for i in ids]
        if not ids:
            return np.zeros((3, 3))
        w = self._weights(ids)
        w = np.ones(len(ids)) if w is None else np.asarray(w, float)
        D = np.einsum("n,nij->ij", w / w.sum(), np.array([self.points[i].drift for i in ids]))
        return 0.5 * (D + D.T)

    def mapped(self, min_n: int = 1) -> set[int]:
        return {i for i, m in self.points.items() if m.n >= min_n}

    def _stale(self, i: int) -> bool:
        """A point out of view when the map restarted (:meth:`_restart_map`): its average
        is still in the previous chain's frame until its next sample, so it neither helps
        define a frame nor gives QUEST a reference vector until then."""
        return self.points[i].restart and not self._restarted_now

    # --- re-identification ------------------------------------------------------------------
    def canonical(self, frame: StereoFrame) -> StereoFrame:
        """The frame with every aliased id replaced by the mapped id it stands for
        (:meth:`_reidentify_new`).  An alias whose mapped id is observed in the same frame
        was wrong (two points at once): it is dropped and the new id starts afresh.
        :attr:`handed_in` then maps each id of the returned frame to the one it had."""
        self.handed_in = {}
        if not self.alias:
            return frame
        raw = [int(i) for i in frame.ids]
        for j in raw:
            if j in self.alias and self.alias[j] in raw:
                del self.alias[j]
        ids = [self.alias.get(i, i) for i in raw]
        keep = np.ones(len(ids), bool)
        seen: set[int] = set()
        for k, i in enumerate(ids):          # two aliases of one id in a frame: first kept
            keep[k] = i not in seen
            seen.add(i)
            if keep[k] and i != raw[k]:
                self.handed_in[i] = raw[k]
        return StereoFrame(t=frame.t, ids=np.array(ids, dtype=int)[keep],
                           p_cam=np.asarray(frame.p_cam)[keep],
                           cov_cam=np.asarray(frame.cov_cam)[keep])

    def _reidentify_new(self, observed: set[int]) -> None:
        """A front end loses a corner's track and starts a new id on the same corner a few
        frames later (512² render: median 11 frames between two ids of one corner, 12.7 mm
        between their averaged coordinates); mapped afresh, every such generation of ids
        adds its own attitude error and the map drifts.  When a new id has
        ``REID_SAMPLES`` samples, the mapped point it coincides with is taken for the same
        feature: Mahalanobis² of the two averaged coordinates (both sample covariances of
        the mean, ``RIGID_FLOOR_M``) within ``REID_GATE``, for exactly one mapped point
        with ``min_samples`` samples that is not observed now, and no observed one (the
        new id might be a second track on a visible point).  The new id's samples are
        dropped; from the next frame on its observations are that point's (eqs. 4-5).
        observed : the ids of this frame that were mapped (rigid-fit inliers)."""
        targets = set(self.alias.values())
        new = [j for j in observed if j in self.points and self.points[j].n == REID_SAMPLES
               and j not in self.bridged and j not in targets]
        if not new:
            return
        cand = [i for i, m in self.points.items() if m.n >= self.min_samples and i not in new]
        if not cand:
            return
        Xc, Cc = self.coords(cand)
        Cc = np.nan_to_num(Cc, nan=0.0)
        is_obs = np.array([i in observed for i in cand])
        floor = RIGID_FLOOR_M**2 * np.eye(3)
        for j in new:
            xj, Cj = self.coords([j])
            r = Xc - xj[0]
            S = Cc + np.nan_to_num(Cj[0], nan=0.0) + floor
            d2 = np.einsum("ni,ni->n", r, np.linalg.solve(S, r[..., None])[..., 0])
            inside = d2 <= REID_GATE
            if inside.sum() != 1 or (inside & is_obs).any():
                continue
            i = cand[int(np.flatnonzero(inside)[0])]
            self.alias[j] = i
            del self.points[j]

    # --- loop closure -----------------------------------------------------------------------
    def close_loop(self) -> LoopClosure | None:
        """Register the points just mapped (:meth:`map_pending`) to the old part of the map
        and, when the registration is unambiguous, move the recently seen part onto it.

        Why: a corner that returns after the target has turned (a revolution: ~600 frames)
        comes back under a new id, mapped afresh with the attitude of its mapping time; the
        map has drifted by then (512², 300 s: two ids of one corner a revolution apart lie
        ~80 mm apart, against 22–62 mm to the nearest other corner), so no per-point gate
        (:meth:`_reidentify_new`) can join them.  The drift of the points in view is,
        however, nearly one rigid transform of the whole constellation: after it, the true
        pairs lie 2–16 mm apart (median per snapshot, notes §15).  So: young = the points in
        view with ``REID_SAMPLES`` samples; old = points with as many, unseen for
        ``CLOSURE_GAP_S``.  RANSAC (:func:`_register`, module constants): a triplet of
        young points, each paired with a random old point within ``CLOSURE_SEARCH_M`` that
        keeps its distances to the earlier pairs' old points (within 2 ``CLOSURE_TOL_M``),
        gives a rigid transform (``rigid_fit``, Wahba's problem by SVD); its inliers are the
        young points whose transformed coordinates lie within ``CLOSURE_TOL_M`` of an old
        point; the best is refitted on its inliers.
        Accepted (module constants), the map moves by ``CLOSURE_GAIN`` × the registered
        correction: fully every point seen within ``CLOSURE_GAP_S`` (the part of the map
        that shares the current drift), and a point last seen between the previous
        closure and then by the share of the drift it had grown by (linear in time, as a
        pose graph spreads a loop's error).  The gain is below one because one
        registration of 10–20 points whose coordinates each carry 5–13 mm is itself
        uncertain by ~1° (corrections in a row disagreed by that much at gain 1, notes
        §15): successive closures average.  The caller moves its state with the map
        (``BackEnd._follow_closure``).  Tried every ``CLOSURE_EVERY`` frames; method
        "rigid" only.  The old map is the reference: it was built first, nearer Σf,0 as
        the first frame defined it."""
        if self.method != "rigid" or self._last_mapped is None:
            return None
        self._frames_since_closure_try += 1
        if self._frames_since_closure_try < CLOSURE_EVERY:
            return None
        self._frames_since_closure_try = 0
        observed, t = self._last_mapped
        young = sorted(i for i in observed if i in self.points
                       and self.points[i].n >= REID_SAMPLES)
        old = [i for i, m in self.points.items()
               if m.n >= REID_SAMPLES and m.t_last < t - CLOSURE_GAP_S]
        if self.map_adjust:
            # the points in view that are old themselves (first seen before the gap) are
            # their own old points: anchors that register onto themselves, so that the new
            # ones need not carry the registration alone
            old += [i for i in young if self.points[i].t_first < t - CLOSURE_GAP_S]
        reg = None
        if len(young) >= CLOSURE_MIN_INLIERS and len(old) >= 3:
            Y, _ = self.coords(young)
            O, _ = self.coords(old)
            reg = _register(Y, O, self._rng, 0.0 if self.map_adjust else CLOSURE_MIN_MOVE_M)
        if self.map_adjust:
            if reg is None or not self._twin(t, young, old, Y, O, *reg):
                return None
            return self._adjust(t, len(young), len(old))
        if reg is None:
            return None
        R, tv, inl, j = reg
        n_in = int(inl.sum())
        # registration covariance, first order: residual scatter σ² per axis over the
        # inliers; rotation about their centroid (Σ [v×]ᵀ[v×])⁻¹ σ², translation σ²/n
        c = Y[inl].mean(axis=0)
        s2, cov_theta = _fit_scatter(Y[inl], O[j[inl]], R, tv)
        cov_theta = CLOSURE_GAIN**2 * cov_theta                       # of the applied share
        cov_t = CLOSURE_GAIN**2 * s2 / n_in * np.eye(3)
        # the applied correction, about the matched points' centroid c: rotation
        # exp(g log D), shift g (D c + d − c); a point last seen at t_i between the last
        # closure (or the first frame) and t − gap carries the share
        # f = (t_i − t_prev) / (t − t_prev) of the drift and moves by f of that
        shift = CLOSURE_GAIN * (R @ c + tv - c)
        rv = CLOSURE_GAIN * rotvec_from_quat(quat_from_dcm(R))
        R = dcm_from_quat(quat_from_rotvec(rv))
        tv = c + shift - R @ c
        t_prev = (self.closures[-1].t_s if self.closures
                  else self.frames[0].t if self.frames else 0.0)
        # map drift (map_drift_cov): the young frame's error is the old one's plus what it
        # grew by, e_y = e_o + Δ; moved by the share g of the correction it keeps (1 − g) Δ
        # and takes the registration's error: B' = B_o + (1 − g)² (B − B_o) + f² cov_theta
        old_in = [old[k] for k in np.asarray(j)[inl]]
        B_o = np.mean([self.points[i].drift for i in old_in], axis=0)
        n_moved = 0
        for m in self.points.values():
            if m.t_last >= t - CLOSURE_GAP_S:
                f = 1.0
            else:                                  # t − t_prev > gap here: t_last ≥ t_prev
                f = (m.t_last - t_prev) / max(t - t_prev, 1e-9)
            if f <= 0.0:
                continue
            Rf = R if f >= 1.0 else dcm_from_quat(quat_from_rotvec(f * rv))
            m.move(Rf, c + f * shift - Rf @ c)
            lam, E = np.linalg.eigh(0.5 * (m.drift + m.drift.T) - B_o)
            grown = (E * np.clip(lam, 0.0, None)) @ E.T
            m.drift = B_o + (1.0 - CLOSURE_GAIN * min(f, 1.0))**2 * grown + f**2 * cov_theta
            n_moved += 1
        lc = LoopClosure(t_s=float(t), R=R, t=tv, n_inliers=n_in, n_young=len(young),
                         n_old=len(old), cov_theta=cov_theta, cov_t=cov_t,
                         centroid=c, n_moved=n_moved)
        self.closures.append(lc)
        return lc

    def _twin(self, t: float, young: list[int], old: list[int], Y: np.ndarray,
              O: np.ndarray, R: np.ndarray, tv: np.ndarray, inl: np.ndarray,
              j: np.ndarray) -> int:
        """``map_adjust``: record each registered young point (first seen within
        ``CLOSURE_GAP_S``) and the old point it landed on as twins — one corner under two
        ids, drawn together in the adjustment with σ the registration's residual scatter
        per axis, at least ``RIGID_FLOOR_M`` (a corner seen from another side is a
        neighbouring junction a few millimetres off, as the rigid fit allows).  Not joined
        into one id: at 512² a young point lands within the registration's tolerance of a
        neighbouring junction 1-4 cm from its own corner about as often as on its own
        (notes §25), and a hard join of two physical points bends the whole adjusted map; a
        twin pulls with a bounded force (the Huber weight).  Returns how many new pairs
        were recorded."""
        s2, _ = _fit_scatter(Y[inl], O[j[inl]], R, tv)
        sigma = max(float(np.sqrt(s2)), RIGID_FLOOR_M)
        new = 0
        for k in np.flatnonzero(inl):
            y, o = young[k], old[int(j[k])]
            if y == o or self.points[y].t_first < t - CLOSURE_GAP_S or (y, o) in self.twins:
                continue
            self.twins[(y, o)] = sigma
            new += 1
        return new

    def _adjust(self, t: float, n_young: int, n_old: int) -> LoopClosure | None:
        """``map_adjust``: new twins were found across the loop (:meth:`_twin`): adjust
        every keyframe's pose and every point together, the twins drawn together
        (:func:`estimators.map_adjust.bundle_adjust`).  They tie the loop's ends, and the
        adjustment spreads its error over the poses that made it, instead of moving the
        recent part of the map onto the old as it was (``CLOSURE_GAIN``).  The points in
        view moved nearly rigidly; that move, the least-squares rigid fit of their
        coordinates before onto after, is returned as the closure the filters follow
        (``BackEnd._follow_closure``), with the fit's residual scatter as its uncertainty.
        A point's map drift becomes the rotation covariance, against the held first
        keyframe, of the keyframe nearest its last sample."""
        if len(self.keyframes) < 2:
            return None
        observed, _ = self._last_mapped
        view = sorted({self.alias.get(i, i) for i in observed} & set(self.points))
        before = {i: self.points[i].mean.copy() for i in view}
        before_all = {i: m.mean.copy() for i, m in self.points.items()}
        kfs = []
        for f in self.keyframes:
            seen: dict[int, int] = {}
            for n, i in enumerate(f.ids):
                i = self.alias.get(int(i), int(i))
                if i in self.points:
                    seen.setdefault(i, n)
            keep = list(seen.values())
            kfs.append(Keyframe(f.t, np.array(list(seen), int), f.p_cam[keep],
                                f.cov_cam[keep], f.R_cam_from_feat0, f.origin_cam))
        kfs = [f for k, f in enumerate(kfs) if k == 0 or len(f.ids)]
        K = len(kfs)
        cov_at = sorted(set(np.linspace(0, K - 1, min(K, ADJUST_COV_KEYFRAMES)).astype(int)))
        twins = [(self.alias.get(a, a), self.alias.get(b, b), sg)
                 for (a, b), sg in self.twins.items()]
        try:
            adj = bundle_adjust(kfs, {i: m.mean for i, m in self.points.items()},
                                ADJUST_FLOOR_M, RIGID_GATE, ADJUST_ITERATIONS,
                                cov_keyframes=cov_at, twins=twins)
        except ValueError:                   # nothing but the held keyframe is well posed
            return None
        self.keyframes = [Keyframe(f.t, f.ids, f.p_cam, f.cov_cam, adj.R_cam_from_feat0[k],
                                   adj.origin_cam[k]) for k, f in enumerate(kfs)]
        k_cov = sorted(adj.cov_rot_feat0)                  # the adjusted ones of cov_at
        t_cov = np.array([kfs[k].t for k in k_cov])
        for i, x in adj.X_feat0.items():
            m = self.points[i]
            m.mean = np.array(x, float)
            m.drift = adj.cov_rot_feat0[k_cov[int(np.argmin(np.abs(t_cov - m.t_last)))]]
        view = [i for i in view if i in adj.X_feat0]
        if len(view) < 3:
            return None
        A = np.array([before[i] for i in view])
        B = np.array([self.points[i].mean for i in view])
        fit = rigid_fit(A, B)
        if fit is None:
            return None
        R, tv = fit
        c = A.mean(axis=0)
        s2, cov_theta = _fit_scatter(A, B, R, tv)
        ids = [i for i in adj.X_feat0 if i in before_all]
        whole = rigid_fit(np.array([before_all[i] for i in ids]),
                          np.array([adj.X_feat0[i] for i in ids])) if len(ids) >= 3 else None
        lc = LoopClosure(t_s=float(t), R=R, t=tv, n_inliers=len(twins), n_young=n_young,
                         n_old=n_old, cov_theta=cov_theta, cov_t=s2 / len(view) * np.eye(3),
                         centroid=c, n_moved=len(adj.X_feat0),
                         R_map=None if whole is None else whole[0],
                         t_map=None if whole is None else whole[1])
        self.closures.append(lc)
        self.adjustments.append({"t": float(t), "twins": len(twins), "keyframes": K,
                                 "points": len(adj.X_feat0), "iterations": adj.iterations,
                                 "chi2_per_dof": adj.chi2_per_dof,
                                 "downweighted": adj.n_down, "observations": adj.n_obs,
                                 "view_moved_deg": _angle_deg(R)})
        return lc

    # --- frame management -------------------------------------------------------------------
    def _build_feat0(self, obs: dict[int, np.ndarray], t: float) -> bool:
        ids = self.initial_ids
        if ids is None:
            if len(obs) < self.START_POINTS and self._start_waited < self.START_WAIT_FRAMES:
                self._start_waited += len(obs) >= 3
                return False
            keys = np.array(sorted(obs))
            ids = largest_triangle(keys, np.array([obs[i] for i in keys]))
            if ids is None:
                return False
        elif not all(i in obs for i in ids):
            return False
        self.frames.append(FrameDefinition(k=0, ids=ids, R_featk_from_feat0=np.eye(3),
                                           origin_feat0=np.zeros(3), t=t))
        return True

    def _reframe(self, obs: dict[int, np.ndarray], t: float) -> bool:
        fresh = {i for i in obs if i in self.points and not self._stale(i)}
        cand = sorted(fresh & self.mapped(self.min_samples))
        ids = None
        if self.reframe_ids is not None and len(self.frames) == 1 and \
                all(i in cand for i in self.reframe_ids):
            ids = self.reframe_ids
        # a young map (a frame point lost on the frame after Σf,0 was built) has too few
        # points with min_samples samples: fall back to fewer samples rather than stall —
        # no frame held means no samples are added, so the tracker would never recover
        n = self.min_samples
        while ids is None and n >= 1:
            cand = sorted(fresh & self.mapped(n))
            if len(cand) >= 3:
                X, _ = self.coords(cand)
                ids = largest_triangle(np.array(cand), X)
            n -= 1
        if ids is None:
            return False
        X, CX = self.coords(ids)
        R_feat0_from_featk = triad(*X)                                          # eq. (10)
        g = self._reframe_error_jacobian(X)
        C_o = np.nan_to_num(CX[0], nan=0.0)
        prev = self.current
        # the new origin was mapped under the previous chain: its error is its averaging
        # error plus [L×] δ_prev + η_o,prev, L = X_o − X_o,prev (the previous frame's pose
        # error carried to it); δ of the new frame adds the previous δ (chain_cov above)
        L = skew(X[0] - prev.origin_feat0)
        origin_cov = (C_o + L @ prev.chain_cov @ L.T + prev.origin_cov
                      + L @ prev.chain_origin_cov + prev.chain_origin_cov.T @ L.T)
        self.frames.append(FrameDefinition(
            k=len(self.frames), ids=tuple(ids), R_featk_from_feat0=R_feat0_from_featk.T,
            origin_feat0=X[0].copy(), t=t,
            chain_cov=self._reframe_error_cov(X, CX, g) + prev.chain_cov,
            origin_cov=0.5 * (origin_cov + origin_cov.T),
            chain_origin_cov=(g[:, 0:3] @ C_o + prev.chain_cov @ L.T
                              + prev.chain_origin_cov)))
        if self.remap_after_reframe and self.method != "rigid":
            self._restart_map()
        return True

    def _restart_map(self) -> None:
        """After a reframe, every point's average starts again with its next sample.  On the
        reframe's own frame QUEST still reads the old averages; a point out of view keeps
        its old one until it is seen again, but is left out of new frames and QUEST
        meanwhile (:meth:`_stale`).

        Samples mapped from here on go through the new chain, i.e. into the frame
        R_cam_from_feat0 = true · exp([δ×]) with the origin at the frozen ρ_{f,0}^{f,k}:
        X' = exp(−[δ×]) (X − X_o) + X_o + η_o.  Averaged with the samples taken before
        (true frame) the map would be a mixture whose share of old samples decays as 1/t —
        a drifting offset of eq. (17) that the KF reads as ρ̇ and b (docs/estimation-notes
        §12).  Restarted, the map lies in the chain's frame and the residual of eq. (17) is
        the constant C [η_o + δ × (X_o − o_r + b)] from the next frame on (the KF's
        sensitivity, BackEnd); the frame itself is held by the coordinates it was built
        from (frozen in its FrameDefinition)."""
        for m in self.points.values():
            m.restart = True
        self._restarted_now = True

    @staticmethod
    def _reframe_error_jacobian(X: np.ndarray) -> np.ndarray:
        """G (3, 9) = ∂δ/∂X of eq. (10)'s frame error δ with respect to the three points'
        feat0 coordinates X (3, 3) [m] (origin, x, plane), by forward differences [rad/m]."""
        pts = np.repeat(X[None], 10, axis=0)
        for j in range(3):
            for a in range(3):
                pts[1 + 3 * j + a, j, a] += FD_STEP_M
        R = triad(pts[:, 0], pts[:, 1], pts[:, 2])                 # R_feat0_from_featk (10,3,3)
        # R_cam_from_feat0' = R_cam_from_feat0 exp([δ×])  ⇒  exp([δ×]) = R₀ R_kᵀ
        dR = np.einsum("ij,klj->kil", R[0], R[1:])                        # R₀ R_kᵀ
        return np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0],
                         dR[:, 1, 0] - dR[:, 0, 1]], axis=0) / (2.0 * FD_STEP_M)  # (3, 9)

    @classmethod
    def _reframe_error_cov(cls, X: np.ndarray, CX: np.ndarray,
                           g: np.ndarray | None = None) -> np.ndarray:
        """(3, 3) [rad²] covariance of δ (FrameDefinition.chain_cov) from the three points'
        averaged coordinates X (3, 3) [m] with covariances CX (3, 3, 3) [m²] (NaN = 0):
        G Σ Gᵀ with G (3, 9) = ∂δ/∂X (:meth:`_reframe_error_jacobian`, or ``g``)."""
        g = cls._reframe_error_jacobian(X) if g is None else g
        S = np.zeros((9, 9))
        for j in range(3):
            S[3 * j:3 * j + 3, 3 * j:3 * j + 3] = np.nan_to_num(CX[j], nan=0.0)
        P = g @ S @ g.T
        return 0.5 * (P + P.T)

    def bridge(self, ids, X_feat0: np.ndarray, t: float,
               drift: np.ndarray | None = None) -> None:
        """Map points across a gap in which no frame can be held (no three mapped points in
        view): X_feat0 (N, 3) [m] are feat0 coordinates of ``ids`` that the caller predicts
        (the back end: from its filters' predicted attitude and position).  Only points
        without measured coordinates take the sample; the next ``process`` re-establishes a
        frame on them (eq. 10) and the chain to Σf,0 goes on, carrying the prediction's
        error as a constant bias (like any re-established frame's); ``drift`` (3, 3)
        [rad²] is that bias's rotation covariance (:meth:`map_drift_cov`)."""
        new_gap = not self.bridges or self.bridges[-1]["closed"]
        if new_gap:
            self.bridges.append({"t": float(t), "ids": [], "closed": False})
        for i, x in zip(ids, np.asarray(X_feat0, float)):
            i = int(i)
            if i in self.points and i not in self.bridged:
                continue
            self.points.setdefault(i, _Mapped()).add(x, t, drift)
            self.bridged.add(i)
            if i not in self.bridges[-1]["ids"]:
                self.bridges[-1]["ids"].append(i)

    # --- measurement ------------------------------------------------------------------------
    def _triad(self, obs: dict[int, np.ndarray]) -> np.ndarray:
        """R_cam_from_feat0 (3, 3) by TRIAD on the current frame's points, eqs. (2), (15)."""
        fr = self.current
        o, x, p = fr.ids
        return triad(obs[o], obs[x], obs[p]) @ fr.R_featk_from_feat0

    def _quest_vectors(self, used: list[int]) -> tuple[list[int], np.ndarray | None]:
        """(ids, v_feat0 (m, 3)) of QUEST's reference vectors (eq. 6), or None if degenerate."""
        fr = self.current
        others = [i for i in used if i != fr.ids[0] and not self._stale(i)]
        if len(others) < 2:
            return others, None
        X, _ = self.coords(others)
        v = X - fr.origin_feat0
        u = v / np.linalg.norm(v, axis=1, keepdims=True)
        sv = np.linalg.svd(u, compute_uv=False)
        if sv[1] < 0.2 * sv[0]:                  # all vectors nearly parallel: no attitude
            return others, None
        return others, v

    def _quest(self, obs: dict[int, np.ndarray], others: list[int],
               v_feat0: np.ndarray) -> np.ndarray:
        """R_cam_from_feat0 (3, 3) by QUEST, eqs. (7)-(9)."""
        o = self.current.ids[0]
        v_cam = np.array([obs[i] for i in others]) - obs[o]                     # eq. (7)
        return quest(v_feat0, v_cam, quest_weights(v_feat0)).T

    def _rigid(self, obs: dict[int, np.ndarray], used: list[int]
               ) -> tuple[np.ndarray, np.ndarray] | None:
        """(R_cam_from_feat0 (3, 3), feat0 origin in cam (3,) [m]) of the rigid fit of the
        mapped points ``used`` (module doc), or None with fewer than three that span a plane.

        Weights (once :meth:`_rigid_gated` has set them for this frame, ``_fit_w``): the
        information 1 / tr(cov_cam + R Cov(X) Rᵀ + floor² I) of each point's residual, so
        that a point mapped from three samples counts less than one averaged over a hundred
        (the points lie at nearly one range, so cov_cam alone is alike for all; the map's
        own scatter is not).  Equal weights in the frame's first fit, the one the outlier
        gate starts from.  300 s at 512², two front ends' measurements: UKF attitude RMS over
        50–300 s 1.44 → 1.05° and 2.34 → 2.03° (notes §15)."""
        if len(used) < 3:
            return None
        X, _ = self.coords(used)
        return rigid_fit(X, np.array([obs[i] for i in used]),   # R_cam_from_feat0, origin
                         self._weights(used))

    def _weights(self, used: list[int]) -> np.ndarray | None:
        """The rigid-fit weights of ``used`` set by the last :meth:`_rigid_gated` (this
        frame's), or None (equal weights) when some point has none."""
        if self._fit_w is None or not all(i in self._fit_w for i in used):
            return None
        return np.array([self._fit_w[i] for i in used])

    def _rigid_gated(self, obs: dict[int, np.ndarray], cov: dict[int, np.ndarray],
                     used: list[int]) -> tuple[np.ndarray, np.ndarray, list[int]] | None:
        """The rigid fit with outliers left out: (R_cam_from_feat0, origin in cam, inlier
        ids), or None.

        Points with ``min_samples`` samples fit first (when at least four are in view, else
        all mapped points: a young map); a point is an outlier when its residual
        p − (R X + t) fails the χ²(3) gate ``RIGID_GATE`` against cov_cam + R Cov(X) Rᵀ +
        ``RIGID_FLOOR_M``² I (Cov(X) of a single sample taken as cov_cam); refit without the
        outliers, twice.  The front end's false matches (a few %) would otherwise tilt the
        fit."""
        mature = [i for i in used if self.points[i].n >= self.min_samples]
        cand = mature if len(mature) >= 4 else list(used)
        self._fit_w = None
        fit = self._rigid(obs, cand)
        if fit is None:
            return None
        X, CX = self.coords(used)
        P = np.array([obs[i] for i in used])
        C = np.array([cov[i] for i in used])
        for _ in range(2):
            R, t = fit
            CXc = np.where(np.isfinite(CX), R @ CX @ R.T, C)
            S = C + CXc + RIGID_FLOOR_M**2 * np.eye(3)
            self._fit_w = {i: 1.0 / float(np.trace(Si)) for i, Si in zip(used, S)}
            r = P - (X @ R.T + t)
            d2 = np.einsum("ni,ni->n", r, np.linalg.solve(S, r[..., None])[..., 0])
            inl = [i for i, ok in zip(used, d2 <= RIGID_GATE) if ok]
            new = self._rigid(obs, inl)
            if new is None:
                return None
            fit = new
        return fit[0], fit[1], inl

    def _attitudes(self, obs: dict[int, np.ndarray], used: list[int]):
        """(R_triad, R_quest) of R_cam_from_feat0 from observed points obs (id -> (3,))."""
        others, v = self._quest_vectors(used)
        return self._triad(obs), None if v is None else self._quest(obs, others, v)

    def _triad_sensitivity(self, obs: dict[int, np.ndarray], ids: list[int]) -> np.ndarray:
        """``sensitivity`` for TRIAD: its 9 forward differences in one batched call."""
        fr = self.current
        base = np.array([obs[i] for i in fr.ids])                            # (3, 3)
        pts = np.repeat(base[None], 10, axis=0)                              # (10, 3, 3)
        for j in range(3):
            for a in range(3):
                pts[1 + 3 * j + a, j, a] += FD_STEP_M
        R = triad(pts[:, 0], pts[:, 1], pts[:, 2]) @ fr.R_featk_from_feat0     # (10, 3, 3)
        dR = np.einsum("ji,kjl->kil", R[0], R[1:])                            # R0ᵀ R_k
        g = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0],
                      dR[:, 1, 0] - dR[:, 0, 1]], axis=0) / (2.0 * FD_STEP_M)  # (3, 9)
        G = np.zeros((3, 3 * len(ids)))
        for j, i in enumerate(fr.ids):
            if i in ids:
                c = ids.index(i)
                G[:, 3 * c:3 * c + 3] = g[:, 3 * j:3 * j + 3]
        return G

    def sensitivity(self, obs: dict[int, np.ndarray], used: list[int], method: str,
                    ids: list[int]) -> np.ndarray:
        """G (3, 3N): ∂δθ/∂p of R_cam_from_feat0 = R exp([δθ×]) (δθ in feat0 axes, rad/m)
        with respect to the cam coordinates of the points ``ids`` (forward differences).

        Only the points the method reads are perturbed (TRIAD: the frame's three; QUEST:
        the origin and the mapped points), and only that method is re-evaluated.
        """
        if method == "triad":
            return self._triad_sensitivity(obs, ids)
        if method == "rigid":
            if self._rigid(obs, used) is None:
                raise ValueError("sensitivity: no rigid fit for this frame")
            att = lambda o: self._rigid(o, used)[0]                             # noqa: E731
            reads = set(used)
        else:
            others, v = self._quest_vectors(used)
            if v is None:
                raise ValueError("sensitivity: QUEST has no attitude for this frame")
            att = lambda o: self._quest(o, others, v)                          # noqa: E731
            reads = set(others) | {self.current.ids[0]}
        R0T = att(obs).T
        G = np.zeros((3, 3 * len(ids)))
        for j, i in enumerate(ids):
            if i not in reads:
                continue
            pert = dict(obs)
            for a in range(3):
                pi = obs[i].copy()
                pi[a] += FD_STEP_M
                pert[i] = pi
                dR = R0T @ att(pert)
                G[:, 3 * j + a] = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0],
                                            dR[1, 0] - dR[0, 1]]) / (2.0 * FD_STEP_M)
        return G

    def process(self, frame: StereoFrame, defer_mapping: bool = False
                ) -> AttitudeMeasurement | None:
        """Measure this frame's attitude, then map its points; None if no frame can be held.

        Points mapped on earlier frames are used for QUEST; the frame's own samples are
        added to the averages after the attitude is measured — at once, or, with
        ``defer_mapping``, when the caller calls :meth:`map_pending`.
        """
        obs = {int(i): np.asarray(p, float) for i, p in zip(frame.ids, frame.p_cam)}
        cov = {int(i): np.asarray(c, float) for i, c in zip(frame.ids, frame.cov_cam)}
        t = float(frame.t)
        self._restarted_now = False
        if self.current is None:
            if not self._build_feat0(obs, t):
                return None
            chain = True
        else:
            chain = all(i in obs for i in self.current.ids) or self._reframe(obs, t)
        fr = self.current
        first = fr.k == 0 and not self.points
        used = sorted(set(obs) & self.mapped()) if not first else sorted(obs)
        if first:
            # feat0 just built: eq. (4) in the frame itself defines the first coordinates
            R0 = triad(*(obs[i] for i in fr.ids))
            for i in obs:
                self.points.setdefault(i, _Mapped()).add(R0.T @ (obs[i] - obs[fr.ids[0]]), t)
            self.centroid0_feat0 = np.mean([m.mean for m in self.points.values()], axis=0)
            used = sorted(obs)
            if self.map_adjust:             # the adjustment's held keyframe: the gauge
                self.keyframes.append(Keyframe(t, np.array(list(obs), int),
                                               np.array(list(obs.values())),
                                               np.array(list(cov.values())),
                                               R0, obs[fr.ids[0]].copy()))
        if self.method == "rigid" and not first:
            rigid = self._rigid_gated(obs, cov, used)
        else:                                  # first frame, or a diagnostic (TRIAD/QUEST)
            fit = self._rigid(obs, used)
            rigid = None if fit is None else (*fit, used)
        held = rigid is not None if self.method == "rigid" else chain
        if not held:
            return None
        outliers: set[int] = set()
        if self.method == "rigid":
            outliers = set(used) - set(rigid[2])
            used = sorted(set(used) - outliers)
        R_triad = R_quest = None
        if chain:
            R_triad, R_quest = self._attitudes(obs, used)
        if self.method == "rigid":
            R_map, origin_cam = rigid[0], rigid[1]
        else:
            R_map, origin_cam = R_triad, obs[fr.ids[0]] - R_triad @ fr.origin_feat0
        meas = AttitudeMeasurement(t=t, frame_k=fr.k, R_cam_from_feat0_triad=R_triad,
                                   R_cam_from_feat0_quest=R_quest, origin_cam=origin_cam,
                                   used_ids=np.array(used, dtype=int),
                                   R_cam_from_feat0_rigid=None if rigid is None else rigid[0])
        self._pending = None
        if not first:
            self._pending = (obs, outliers, used, R_map, origin_cam, t, cov)
            if not defer_mapping:
                self.map_pending()
        return meas

    def map_pending(self, R_cam_from_feat0: np.ndarray | None = None,
                    attitude_cov: np.ndarray | None = None) -> np.ndarray | None:
        """Add the last processed frame's samples to the averages, eqs. (4)-(5).

        R_cam_from_feat0 : the attitude to map with, or None for the measured one.  The back
        end passes its filter's updated attitude in "rigid" mode: it fuses the dynamics with
        the measurement, so new points inherit less of one frame's fit error and the map
        drifts less over a revolution.  The translation then follows from the inliers'
        centroids (t = p̄ − R X̄, weighted as the fit was), so the points still agree with
        the fit on average.
        attitude_cov : (3, 3) [rad², feat0 axes] covariance of that attitude against the map
        it was measured in; a point's first sample sets its drift to the fit's
        :meth:`map_drift_cov` plus this (None: 0).
        Returns the fit's map drift (3, 3) [rad²], or None when nothing was pending.
        """
        if self._pending is None:
            return None
        obs, outliers, used, R_map, origin_cam, t, cov = self._pending
        self._pending = None
        fit_drift = self.map_drift_cov(used)
        drift = fit_drift if attitude_cov is None else fit_drift + np.asarray(attitude_cov,
                                                                               float)
        if R_cam_from_feat0 is not None and used:
            X, _ = self.coords(used)
            R_map = R_cam_from_feat0
            w = self._weights(used)                # as the fit weighed them (_rigid)
            w = np.ones(len(used)) if w is None else w
            P = np.array([obs[i] for i in used])
            origin_cam = (w @ P - R_map @ (w @ X)) / w.sum()
        for i in obs:                                                           # eqs. (4)-(5)
            if i not in outliers:
                self.points.setdefault(i, _Mapped()).add(R_map.T @ (obs[i] - origin_cam), t,
                                                         drift)
        if self.map_adjust:
            self._mapped_frames += 1
            if self._mapped_frames % ADJUST_KEYFRAME_EVERY == 0:
                ids = [i for i in obs if i not in outliers]
                if ids:
                    self.keyframes.append(Keyframe(t, np.array(ids, int),
                                                   np.array([obs[i] for i in ids]),
                                                   np.array([cov[i] for i in ids]),
                                                   np.array(R_map, float),
                                                   np.array(origin_cam, float)))
        self._restarted_now = False       # a point still waiting for a sample is stale now
        self.bridged -= set(obs)          # measured from here on
        if self.bridges:
            self.bridges[-1]["closed"] = True
        self._last_mapped = (set(obs) - outliers, t)
        if self.reidentify:
            self._reidentify_new(set(obs) - outliers)
        return fit_drift

    def to_json(self, assumed_com_feat0: np.ndarray | None) -> dict:
        """feature_map.json content."""
        return {
            "frame_ids": list(self.frames[0].ids) if self.frames else [],
            # the frame whose measured points defined Σf,0 (the evaluation's true Σf,0)
            "feat0_t_s": self.frames[0].t if self.frames else None,
            "assumed_com_feat0_m": None if assumed_com_feat0 is None
            else [float(v) for v in assumed_com_feat0],
            "points_feat0_m": {str(i): [float(v) for v in m.mean]
                               for i, m in sorted(self.points.items())},
            "reframes": [{"t": f.t, "ids": list(f.ids)} for f in self.frames[1:]],
            "bridges": [{"t": b["t"], "ids": list(b["ids"])} for b in self.bridges],
            "aliases": {str(j): i for j, i in sorted(self.alias.items())},
            "loop_closures": [c.to_json() for c in self.closures],
            "map_adjustments": self.adjustments,
        }
