"""Evaluation of a run against its truth: error series, metrics.json, front-end metrics.

Truth is used here and only here (and in the plots and report built on it).  The filters
estimate in their own frames, so the truth is first brought into them:

* Σf,0 (``feat0``), synthetic mode: rebuilt with TRIAD (paper eq. 2) from the true body
  positions of the three ``frame_ids`` of ``feature_map.json``; ``R_feat0_from_body``
  follows.  Rendered mode, without labels: every track id of measurements.csv gets its
  true body point, the covariance-weighted mean over the track of R_body_from_cam (p_cam −
  p_com_cam) with the true pose (:func:`track_points`).  The true Σf,0 is the frame the
  back end built (:func:`frame_as_built`): TRIAD on the three ``frame_ids`` rows of the
  frame at ``feat0_t_s``, as measured, brought into the body with that frame's true pose —
  what the tracker defined, so neither its measurement noise nor the map's later drift is
  taken from the estimates' errors or added to them by the choice of reference.  The
  map's own orientation at the end against it (``frame.map_rotation_err_deg``) is the
  weighted least-squares rigid fit (Kabsch) of the map's points_feat0_m to the tracks'
  body points (:func:`frame_from_tracks`); tracks that are no body-fixed point of the
  target's surface (the front end's false matches, see :func:`front_end_metrics`) are
  left out.
* ``R_tgt_from_eci = R_feat0_from_body R_body_from_eci`` (Σt axes ∥ Σf,0),
  ``ω_tgt = R_feat0_from_body ω_body``.
* the inertia ratios in tgt axes are ``J_f / J_f[0,0]`` with ``J_f = R J Rᵀ`` (eq. 51, 52);
  for the paper's Table 3 the estimated ratio matrix is rotated back into body axes.
* ``b`` (tgt axes) = assumed centre of mass in feat0 − true centre of mass in feat0, the true
  centre of mass in feat0 being ``R_feat0_from_body (0 − p_origin_body)`` (paper Fig. 1,
  b = o_t → o_r).

Windows (``scn.evaluation``): translation figures from ``convergence_s`` to the end; EKF/UKF
attitude and rate over ``rotation_window_s``; inertia ratios over ``inertia_window_s``.

``converged_s`` (translation) is defined as the earliest frame time after which, up to the
end of the run, every axis of the position error stays within ``CONVERGED_POS_MM``, every
axis of the velocity error within ``CONVERGED_VEL_MM_S`` and every axis of the mass-centre
error within ``CONVERGED_COM_MM``.  The fraction of those samples inside the filter's own
±3σ bound is reported beside it (``inside_3sigma_frac``) — a 3σ test alone cannot define
convergence, because a consistent filter leaves its 3σ band 0.3 % of the time.

Attitude errors are rotation vectors of ``q_est ⊗ q_true⁻¹`` (``estimators.rotations.
attitude_error``), i.e. small-angle errors resolved in tgt axes, the δθ of the EKF/UKF
error state; every other reported error is "estimate minus truth".  The EKF/UKF NEES uses
the filters' own error state [δθ, δω = ω − ω̂, δI = I − Î] (estimators/rotational.py), so
the signs of the rate and ratio parts are flipped there; the KF NEES uses [ρ̂−ρ, ρ̂̇−ρ̇, b̂−b].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from estimators.attitude import triad
from pipeline.estimation import ESTIMATE_COLUMNS, MAP_FITS_FILE
from pipeline.io import RunFileError, read_csv, read_json, read_npz, write_json
from pipeline.truth import Truth
from scenes.config import Scenario, load_scenario

CONVERGED_POS_MM = 10.0      # |position error| per axis after convergence [mm]
CONVERGED_VEL_MM_S = 1.0     # |velocity error| per axis after convergence [mm/s]
CONVERGED_COM_MM = 10.0      # |mass-centre error| per axis after convergence [mm]
ASSOCIATION_TOL_PX = 3.0     # detection ↔ labelled corner association radius [px]
RIGID_GATE_CHI2 = float(chi2.ppf(0.999, 3))  # same body point as its track: Mahalanobis² gate
RIGID_ITERATIONS = 5         # re-takes of a track's mean over its rows inside the gate
SURFACE_TOL_M = 0.03         # a track's mean body point this far off the mesh … [m]
SURFACE_TOL_SIGMA = 3.0      # … and this many σ of that mean: no point of the target
SLIDE_TOL_PX = 2.0           # a row this far across the view from its track's median body
                             # point (left image px) is not that point, whatever its σ says
SPLIT_MIN_ROWS = 5           # labelled rows a track needs for the corner error's split into
                             # its constant and its varying part (_pixel_err_split)
FE_WINDOWS_S = (5.0, 10.0, 25.0, 50.0)  # front-end phase windows [s]: the shortest that gives
FE_MAX_WINDOWS = 12                     # at most this many over the run

RATIO_NAMES = ("Iyy", "Izz", "Ixy", "Ixz", "Iyz")
FILTERS = ("ekf", "ukf")
AXES = "xyz"

# Every figure the paper reports (Yu et al. 2014, section 6 and Table 3).
PAPER = {
    "attitude_determination": {"triad": {"std_deg": [0.27, 0.11, 0.26]},
                               "quest": {"std_deg": [0.19, 0.04, 0.18]}},
    "translation": {"position_err_max_mm": [2.5, 5.5, 3.0],
                    "velocity_err_max_mm_s": [0.2, 0.2, 0.2],
                    "com_err_mm": [2.0, 6.0, 1.1],
                    "converged_s": 20.0},
    "rotation": {
        "ekf": {"attitude_err_max_deg": [0.38, 0.52, 0.34],
                "omega_err_max_deg_s": [0.038, 0.11, 0.038]},
        "ukf": {"attitude_err_max_deg": [0.08, 0.12, 0.08],
                "omega_err_max_deg_s": [0.01, 0.025, 0.01],
                # Table 3: UKF over 200-250 s, in the body axes of eq. (51)
                "inertia_ratios": dict(zip(RATIO_NAMES, [1.29, 1.19, 0.30, 0.25, 0.15])),
                "inertia_ratios_true": dict(zip(RATIO_NAMES, [1.3, 1.2, 0.30, 0.25, 0.15]))},
    },
}


# --------------------------------------------------------------------------- geometry

def triad_R_frame_from_x(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> np.ndarray:
    """R_feat_from_x (3, 3): maps x-frame vectors into the feature frame of p1, p2, p3.

    Paper eq. (2): c1 = p1p2/|p1p2|, c3 = p1p2 × p1p3 / |…|, c2 = c3 × c1, the c's being
    the feature-frame axes written in the x frame (the frame of p1, p2, p3 (3,) [m]).
    """
    return triad(p1, p2, p3).T            # triad gives R_x_from_feat (columns c1, c2, c3)


def ratios_to_matrix(r: np.ndarray) -> np.ndarray:
    """(…, 3, 3) inertia-ratio matrix (I_xx = 1) from (…, 5) [Iyy, Izz, Ixy, Ixz, Iyz]."""
    r = np.asarray(r, float)
    M = np.empty(r.shape[:-1] + (3, 3))
    M[..., 0, 0] = 1.0
    M[..., 1, 1], M[..., 2, 2] = r[..., 0], r[..., 1]
    M[..., 0, 1] = M[..., 1, 0] = r[..., 2]
    M[..., 0, 2] = M[..., 2, 0] = r[..., 3]
    M[..., 1, 2] = M[..., 2, 1] = r[..., 4]
    return M


def matrix_to_ratios(J: np.ndarray) -> np.ndarray:
    """(…, 5) ratios [Iyy, Izz, Ixy, Ixz, Iyz] / Ixx of an inertia matrix (…, 3, 3)."""
    J = np.asarray(J, float)
    return np.stack([J[..., 1, 1], J[..., 2, 2], J[..., 0, 1], J[..., 0, 2], J[..., 1, 2]],
                    axis=-1) / J[..., 0, 0, None]


def rotate_ratios(r: np.ndarray, R_a_from_b: np.ndarray) -> np.ndarray:
    """(…, 5) ratios in frame a from ratios (…, 5) in frame b: J_a = R J_b Rᵀ, / J_a[0,0]."""
    return matrix_to_ratios(R_a_from_b @ ratios_to_matrix(r) @ R_a_from_b.T)


def attitude_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """(N, 3) [rad] rotation vectors of q_est ⊗ q_true⁻¹ (axes of the 'a' frame of q_a_from_b).

    q_est, q_true : (N, 4) scalar-first; rows of q_est with a NaN give NaN.
    """
    q_est = np.atleast_2d(q_est)
    q_true = np.atleast_2d(q_true)
    out = np.full((len(q_est), 3), np.nan)
    ok = (np.all(np.isfinite(q_est), axis=1) & np.all(np.isfinite(q_true), axis=1)
          & (np.linalg.norm(np.nan_to_num(q_est), axis=1) > 0))
    if ok.any():
        Re = Rotation.from_quat(q_est[ok], scalar_first=True)
        Rt = Rotation.from_quat(q_true[ok], scalar_first=True)
        out[ok] = (Re * Rt.inv()).as_rotvec()
    return out


def nees(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(N,) normalised estimation error squared eᵀ P⁻¹ e; NaN where e or P is not finite.

    e : (N, d) estimation error, P : (N, d, d) its stated covariance (same units).
    """
    out = np.full(len(e), np.nan)
    ok = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(P), axis=(1, 2))
    if ok.any():
        x = np.linalg.solve(P[ok], e[ok][..., None])[..., 0]
        out[ok] = np.einsum("ni,ni->n", e[ok], x)
    return out


def chi2_band(dof: int, n_runs: int = 1, level: float = 0.95) -> tuple[float, float]:
    """Two-sided χ² bounds of the average of n_runs NEES/NIS values of ``dof`` dof."""
    a = (1.0 - level) / 2.0
    lo, hi = chi2.ppf([a, 1.0 - a], n_runs * dof) / n_runs
    return float(lo), float(hi)


# --------------------------------------------------------------------------- loading

@dataclass
class RunData:
    """The files of one run directory (see DESIGN.md contracts)."""

    run_dir: Path
    scn: Scenario
    mode: str
    truth: dict[str, np.ndarray]
    est: dict[str, np.ndarray]
    cov: dict[str, np.ndarray] | None
    fmap: dict
    meas: dict[str, np.ndarray] | None
    labels: "Labels | None"
    timing: dict | None
    warnings: list[str] = field(default_factory=list)
    tracks: "TrackPoints | None" = None          # cache of :func:`track_points`
    map_turn: tuple | None = None                # cache of :func:`map_turn` (() for none)


@dataclass(frozen=True)
class Labels:
    """labels.json flattened: one row per (frame, model corner).

    frame : (M,) int; corner : (M,) int model-corner id; p_body : (M, 3) [m] body frame;
    uv_left, uv_right : (M, 2) [px] true pixel positions; vis_left, vis_right : (M,) bool;
    lit : (M,) bool — lit by the sun (not in eclipse, a face toward the sun, unblocked).
    kinds : model-corner id -> kind ("corner", "window", "bus_vertex", … from labels.json's
    model header; empty when the file has none).
    exposure_s : frame -> the sensor's exposure [s] of that frame's images (a camera
    setting, not truth; empty when the file has none).
    """

    frame: np.ndarray
    corner: np.ndarray
    p_body: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    vis_left: np.ndarray
    vis_right: np.ndarray
    lit: np.ndarray
    kinds: dict[int, str] = field(default_factory=dict)
    exposure_s: dict[int, float] = field(default_factory=dict)

    def body_positions(self) -> dict[int, np.ndarray]:
        """Model-corner id -> body position (3,) [m]."""
        uniq, first = np.unique(self.corner, return_index=True)
        return {int(c): self.p_body[i] for c, i in zip(uniq, first)}


def _pick(d: dict, *names, default=None):
    for n in names:
        if n in d:
            return d[n]
    return default


def load_labels(path: str | Path) -> Labels:
    """Read labels.json as written by ``pipeline.render_run`` (truth, evaluation only).

    Layout: ``{"model": {"corners": [{"id", "position_body_m"}, …]}, "frames": [{"frame": k,
    "lit": {id: bool}, "cameras": {"left"|"right": {"corners": [{"id", "uv_px",
    "visible"}, …]}}}, …]}``.  A flat layout (``"frames": [{"frame", "corners": [{"id",
    "p_body_m", "uv_left", "uv_right", "visible_left", "visible_right"}]}]``) is also read.
    """
    data = read_json(path)
    try:
        return _labels_from(data)
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
        raise RunFileError(f"{path}: not labels as satpose writes them ({type(exc).__name__}: "
                           f"{exc}); was it edited? `satpose run --mode rendered --out "
                           f"{Path(path).parent}` writes it again") from None


def _labels_from(data) -> Labels:
    """:func:`load_labels` of the file's JSON value."""
    frames = data["frames"] if isinstance(data, dict) else data
    header = data.get("model", {}).get("corners", []) if isinstance(data, dict) else []
    model = {int(c["id"]): c["position_body_m"] for c in header}
    kinds = {int(c["id"]): str(c["kind"]) for c in header if "kind" in c}
    rows, exposure = [], {}
    for k, fr in enumerate(frames):
        kf = int(_pick(fr, "frame", "index", default=k))
        if fr.get("exposure_s") is not None:
            v = fr["exposure_s"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < np.inf:
                raise ValueError(f"frame {kf}: exposure_s {v!r} is no exposure in seconds")
            exposure[kf] = float(v)
        lit = {int(i): bool(v) for i, v in (fr.get("lit") or {}).items()}
        if "cameras" in fr:
            per = {}
            for side in ("left", "right"):
                for c in fr["cameras"][side]["corners"]:
                    per.setdefault(int(c["id"]), {})[side] = c
            for cid, sides in per.items():
                L, R = sides.get("left", {}), sides.get("right", {})
                rows.append((kf, cid, model.get(cid, [np.nan] * 3),
                             L.get("uv_px"), R.get("uv_px"), bool(L.get("visible", False)),
                             bool(R.get("visible", False)), lit.get(cid, True)))
            continue
        for c in _pick(fr, "corners", "points", "features"):
            cid = int(c["id"])
            rows.append((kf, cid, _pick(c, "p_body_m", "position_body_m",
                                        default=model.get(cid, [np.nan] * 3)),
                         _pick(c, "uv_left", "px_left"), _pick(c, "uv_right", "px_right"),
                         bool(c.get("visible_left", True)), bool(c.get("visible_right", True)),
                         lit.get(cid, True)))
    if not rows:
        z = np.zeros((0,))
        return Labels(z.astype(int), z.astype(int), np.zeros((0, 3)), np.zeros((0, 2)),
                      np.zeros((0, 2)), z.astype(bool), z.astype(bool), z.astype(bool), kinds,
                      exposure)
    f, c, p, ul, ur, vl, vr, li = zip(*rows)
    nan2 = [np.nan, np.nan]
    return Labels(np.array(f), np.array(c), np.array(p, float),
                  np.array([u if u is not None else nan2 for u in ul], float),
                  np.array([u if u is not None else nan2 for u in ur], float),
                  np.array(vl), np.array(vr), np.array(li), kinds, exposure)


# what a rendered run's evaluation takes from each of its other files, when there
RENDERED_FILES = (
    ("labels.json", "the front-end figures (pixel error, match and false-match rates, "
                    "lighting) are"),
    ("glints.npz", "the glint and saturated-face figures and the saturated fraction are"),
    ("camera.json", "the glint and saturated-face figures' image-size check is"),
    ("front_end.json", "the front end's bookkeeping is"))


def load_run(run_dir: str | Path, with_labels: bool = True) -> RunData:
    """Read every file of a run directory that the evaluation uses (``with_labels=False``:
    all but labels.json, the largest, e.g. to check that a finished run reads)."""
    run_dir = Path(run_dir)
    for name in ("scenario.toml", "truth.csv", "estimates.csv", "feature_map.json"):
        if not (run_dir / name).exists():
            raise RunFileError(f"{run_dir}: missing {name} (is this a satpose run "
                               f"directory? `satpose run --out DIR` writes one)")
    scn = load_scenario(run_dir / "scenario.toml")
    labels_path = run_dir / "labels.json"
    meta = getattr(scn, "meta", None)
    # the scenario says which mode wrote the estimates; directories without it (older
    # ones, a render alone: "render") are rendered when they have labels
    mode = getattr(meta, "mode", None)
    if mode not in ("synthetic", "rendered"):
        mode = "rendered" if labels_path.exists() else "synthetic"
    if mode == "rendered" and not (run_dir / "measurements.csv").exists():
        raise RunFileError(f"{run_dir}: missing measurements.csv, from which a rendered run's "
                           f"evaluation takes the filters' frame (the tracks' body points); "
                           f"`satpose run --mode rendered --out {run_dir}` writes it again")
    cov = read_npz(run_dir / "covariances.npz") if (run_dir / "covariances.npz").exists() else None
    meas = read_csv(run_dir / "measurements.csv") if (run_dir / "measurements.csv").exists() else None
    timing = read_json(run_dir / "timing.json") if (run_dir / "timing.json").exists() else None
    labels = (load_labels(labels_path) if with_labels and mode == "rendered"
              and labels_path.exists() else None)
    est, truth = (read_csv(run_dir / n) for n in ("estimates.csv", "truth.csv"))
    for name, table in (("estimates.csv", est), ("truth.csv", truth)):
        if "t" not in table or len(table["t"]) == 0:
            raise RunFileError(f"{run_dir / name}: no rows (or no 't' column); re-run the "
                               f"run that wrote it")
    for name, table, need in (("estimates.csv", est, ESTIMATE_VALUE_COLUMNS),
                              ("truth.csv", truth, Truth.COLUMNS)):
        lacks = [c for c in need if c not in table]
        if lacks:
            raise RunFileError(f"{run_dir / name}: no column {lacks[0]!r}"
                               + (f" (nor {len(lacks) - 1} more)" if len(lacks) > 1 else "")
                               + ", which every run writes; was it edited? Re-run the run "
                               "that wrote it")
    if est["t"][-1] < truth["t"][-1] - 1e-6:        # a run writes both over its frames
        raise RunFileError(f"{run_dir / 'estimates.csv'}: ends at {est['t'][-1]:g} s, "
                           f"truth.csv at {truth['t'][-1]:g} s; was it cut short? Re-run "
                           f"the run that wrote it")
    n = scn.run.n_steps
    for name, table in (("truth.csv", truth), ("estimates.csv", est)):
        if len(table["t"]) < n:
            raise RunFileError(f"{run_dir / name}: {len(table['t'])} rows, ending at "
                               f"{table['t'][-1]:g} s, for the scenario's {n} frames; was it "
                               f"cut short? Re-run the run that wrote it")
    missing = (sorted(set(range(n)) - set(labels.frame.tolist())) if labels is not None
               else [])
    if missing:
        raise RunFileError(f"{labels_path}: no labels for {len(missing)} of the run's {n} "
                           f"frames (the first: frame {missing[0]}); was it cut short or "
                           f"edited? `satpose run --mode rendered --out {run_dir}` writes "
                           f"it again")
    fmap = read_json(run_dir / "feature_map.json")
    lacks = [k for k in FEATURE_MAP_KEYS if not isinstance(fmap, dict) or k not in fmap]
    if lacks:
        raise RunFileError(f"{run_dir / 'feature_map.json'}: no {lacks[0]!r}, which every "
                           f"run writes; was it edited? Re-run the run that wrote it")
    warn = [f"{name} missing: {what} left out" for name, what in RENDERED_FILES
            if mode == "rendered" and not (run_dir / name).exists()]
    glints = run_dir / "glints.npz"
    if mode == "rendered" and glints.exists() and "face_left" not in read_npz(glints):
        warn.append("glints.npz holds no saturated faces (written before they were "
                    "recorded): the saturated-face figures and the saturated fraction are "
                    f"left out; `satpose run --mode rendered --out {run_dir}` writes it again")
    images = run_dir / "images"
    if mode == "rendered" and not (images / "left").is_dir():
        warn.append(f"images/ links to {images.resolve()}, which is not there (moved or "
                    f"removed): the detections figure is left out" if images.is_symlink()
                    else "images/ missing: the detections figure is left out")
    return RunData(run_dir, scn, mode, truth, est, cov, fmap, meas, labels, timing, warn)


FEATURE_MAP_KEYS = ("frame_ids", "assumed_com_feat0_m")   # what the evaluation reads always
# the estimates every run has written: estimates.csv's columns but their σ, the NIS, the
# rigid fit's attitude and the bookkeeping, which came later (a run without them still
# reads, with a warning, and those figures left out)
ESTIMATE_VALUE_COLUMNS = tuple(
    c for c in ESTIMATE_COLUMNS
    if not ("_sig_" in c or c.endswith("_nis") or c.startswith("rigid_")
            or c in ("n_features", "frame_k")))


def _cols(d: dict, names: list[str], warn: list[str], src: str) -> np.ndarray:
    """(N, len(names)) stack of columns; a missing column is NaN (and noted in ``warn``)."""
    n = len(next(iter(d.values()))) if d else 0
    out = []
    for name in names:
        if name in d:
            out.append(d[name])
        else:
            out.append(np.full(n, np.nan))
            warn.append(f"{src}: column {name} missing")
    return np.column_stack(out) if out else np.zeros((n, 0))


# --------------------------------------------------------------------------- association

def associate_detections(meas: dict[str, np.ndarray], labels: Labels,
                         tol_px: float = ASSOCIATION_TOL_PX) -> dict[str, np.ndarray]:
    """Associate each measurement row with the nearest labelled model corner (truth only).

    For every row of measurements.csv the nearest corner visible in the left image of the
    same frame is taken if it lies within ``tol_px``; the same is done in the right image.
    Each track id is then given the corner most of its rows were associated with.

    Returns a dict of (R,) arrays over the rows: ``corner_left``, ``corner_right`` (−1: none
    within tol), ``dist_left``, ``dist_right`` [px], ``track_corner`` (the track's majority
    corner, −1: none), ``label_row`` (row of ``labels`` for the left association, −1), and
    ``track_map``: dict track id -> corner id.
    """
    R = len(meas["t"])
    out = {k: np.full(R, -1, int) for k in ("corner_left", "corner_right", "track_corner",
                                           "label_row")}
    out["dist_left"] = np.full(R, np.inf)
    out["dist_right"] = np.full(R, np.inf)
    frames = meas["frame"].astype(int)
    for k in np.unique(frames):
        rows = np.flatnonzero(frames == k)
        lab = np.flatnonzero(labels.frame == k)
        for side, vis in (("left", labels.vis_left), ("right", labels.vis_right)):
            cand = lab[vis[lab]]
            if len(cand) == 0:
                continue
            uv = np.column_stack([meas[f"u_{side}"][rows], meas[f"v_{side}"][rows]])
            ref = getattr(labels, f"uv_{side}")[cand]
            d = np.linalg.norm(uv[:, None, :] - ref[None, :, :], axis=2)
            j = np.argmin(d, axis=1)
            dmin = d[np.arange(len(rows)), j]
            ok = dmin <= tol_px
            out[f"dist_{side}"][rows] = dmin
            out[f"corner_{side}"][rows[ok]] = labels.corner[cand[j[ok]]]
            if side == "left":
                out["label_row"][rows[ok]] = cand[j[ok]]
    track_map: dict[int, int] = {}
    ids = meas["id"].astype(int)
    for tid in np.unique(ids):
        c = out["corner_left"][ids == tid]
        c = c[c >= 0]
        track_map[int(tid)] = int(np.bincount(c).argmax()) if len(c) else -1
    out["track_corner"] = np.array([track_map[int(i)] for i in ids], int)
    out["track_map"] = track_map
    return out


def _true_points_cam(truth_row: dict, scn: Scenario, p_body: np.ndarray) -> np.ndarray:
    """(M, 3) [m] true body points p_body (M, 3) in cam at one truth row (dict of scalars)."""
    q_b = [truth_row[f"q_body_from_eci_{a}"] for a in "wxyz"]
    q_c = [truth_row[f"q_chs_from_eci_{a}"] for a in "wxyz"]
    R_cam_from_body = (np.asarray(scn.camera.R_cam_from_chs, float)
                       @ Rotation.from_quat(q_c, scalar_first=True).as_matrix()
                       @ Rotation.from_quat(q_b, scalar_first=True).as_matrix().T)
    p_com = np.array([truth_row[f"p_com_cam_{a}_m"] for a in AXES])
    return p_body @ R_cam_from_body.T + p_com


def _read_glints(run: RunData) -> dict | None:
    """The run's glints.npz (name -> array), or None where it has none."""
    path = Path(run.run_dir) / "glints.npz"
    return read_npz(path) if path.exists() else None


def near_glint(run: RunData, queries: list[tuple[np.ndarray, np.ndarray, str]],
               what: str = "glint", glints: dict | None = None) -> list[np.ndarray] | None:
    """For each query (frames (N,), uv (N, 2) [px], camera "left" | "right"): (N,) bool, a
    glint (``what`` "glint") or a face in saturation (``what`` "face") in that image near
    uv: in uv's cell or one of its 8 neighbours, cells of ``cell_px`` (3 px at 512 px width,
    scaled; at least that far around uv, at most twice).

    The cells are the run's glints.npz, written in the rendered mode's pass over the images
    (:func:`pipeline.frontend.detect.saturation_cells`: small regions saturated in the raw
    image, and larger ones; no truth).  None — no figure rather than a wrong one — when the
    run has none (written before it existed, or before it held saturated faces), when it
    lacks a queried frame, or when its image size is not the run's camera.json's.
    ``glints``: the file as :func:`_read_glints` gives it, if already read.
    """
    import cv2

    run_dir = Path(run.run_dir)
    z = _read_glints(run) if glints is None else glints
    if z is None:
        return None
    prefix = {"glint": "", "face": "face_"}[what]
    if f"{prefix}left" not in z or any(len(z[f"{prefix}{side}"]) != len(z["frames"])
                                       for side in ("left", "right")):
        return None
    frames, c = z["frames"], int(z["cell_px"])
    packed = {"left": z[f"{prefix}left"], "right": z[f"{prefix}right"]}
    shape = [int(x) for x in z["image_shape"]]
    w = -(-shape[1] // c)                              # cells per row
    cam = run_dir / "camera.json"
    if cam.exists():
        data = read_json(cam)
        if [data.get("height"), data.get("width")] != shape:
            return None
    asked = np.unique(np.concatenate([np.asarray(q[0], int) for q in queries] or [[]]))
    if not np.isin(asked, frames).all():
        return None
    out = [np.zeros(len(f), bool) for f, _, _ in queries]
    for side in ("left", "right"):
        mine = [j for j, q in enumerate(queries) if q[2] == side]
        cells, rows_of = {}, {}
        for j in mine:
            f = np.asarray(queries[j][0], int)
            cells[j] = np.floor(np.nan_to_num(np.asarray(queries[j][1], float), nan=-1e9) / c
                                ).astype(np.int64)
            order = np.argsort(f, kind="stable")      # the query's rows grouped by frame
            rows_of[j] = (order, np.searchsorted(f[order], frames, "left"),
                          np.searchsorted(f[order], frames, "right"))
        for row in range(len(frames)):
            near = None
            for j in mine:
                order, lo, hi = rows_of[j]
                sel = order[lo[row]:hi[row]]
                if len(sel) == 0:
                    continue
                if near is None:
                    grid = np.unpackbits(packed[side][row], axis=-1)[:, :w]
                    near = cv2.dilate(grid, np.ones((3, 3), np.uint8)).astype(bool)
                cu, cv_ = cells[j][sel, 0], cells[j][sel, 1]
                ok = (cu >= 0) & (cv_ >= 0) & (cu < near.shape[1]) & (cv_ < near.shape[0])
                out[j][sel[ok]] = near[cv_[ok], cu[ok]]
    return out


def _clipped_by_frame(run: RunData, glints: dict | None = None) -> np.ndarray | None:
    """(n_frames, 2) the saturated fraction of each frame's left and right image, from the
    run's glints.npz (``saturated_fraction``; NaN for a frame it lacks; ``glints``: the file
    if already read), or None where the file has no such record or rows for frames the run
    lacks."""
    z = _read_glints(run) if glints is None else glints
    if z is None or "saturated_fraction" not in z:
        return None
    frac = np.asarray(z["saturated_fraction"], float)
    frames = np.asarray(z["frames"], int)
    n = len(run.truth["t"])
    if (len(frames) == 0 or frac.shape != (len(frames), 2) or frames.min() < 0
            or frames.max() >= n):
        return None
    out = np.full((n, 2), np.nan)
    out[frames] = frac
    return out


def saturated_fraction(run: RunData, clipped: np.ndarray | None = None) -> dict | None:
    """How much of the images the sensor clipped (:func:`_clipped_by_frame`, or its result
    ``clipped``): the fraction of saturated pixels over all images (``mean``), the largest
    of any image (``max``) and its frame's time (``t_max_s``).  None where the run has no
    such record."""
    clipped = _clipped_by_frame(run) if clipped is None else clipped
    if clipped is None:
        return None
    k = np.flatnonzero(np.isfinite(clipped).all(axis=1))
    if not len(k):
        return None
    worst = k[int(np.argmax(clipped[k].max(axis=1)))]
    return {"mean": float(clipped[k].mean()), "max": float(clipped[worst].max()),
            "t_max_s": float(np.asarray(run.truth["t"], float)[worst])}


def _exposure_by_frame(run: RunData) -> np.ndarray | None:
    """(n_frames,) each frame's exposure [s] as labels.json records it (NaN for a frame it
    lacks), or None where it records none."""
    rec = run.labels.exposure_s if run.labels is not None else {}
    n = len(run.truth["t"])
    k = [f for f in rec if 0 <= f < n]
    if not k:
        return None
    out = np.full(n, np.nan)
    out[k] = [rec[f] for f in k]
    return out


def exposure(run: RunData, by_frame: np.ndarray | None = None) -> dict | None:
    """The images' exposures (:func:`_exposure_by_frame`, or its result ``by_frame``): the
    median, shortest and longest [s] over the frames that record one (``n_frames`` of
    them), the time the shortest first occurs, and whether the scenario's auto-exposure
    set them; None where labels.json records none.  With auto-exposure it shows how far the
    metering went."""
    e = _exposure_by_frame(run) if by_frame is None else by_frame
    k = np.flatnonzero(np.isfinite(e)) if e is not None else []
    if not len(k):
        return None
    short = k[int(np.argmin(e[k]))]
    return {"median": float(np.median(e[k])), "min": float(e[short]), "max": float(e[k].max()),
            "t_min_s": float(np.asarray(run.truth["t"], float)[short]), "n_frames": len(k),
            "auto": bool(run.scn.render.sensor.auto_exposure)}


def _longest_run(mask: np.ndarray) -> int:
    best = cur = 0
    for m in mask:
        cur = cur + 1 if m else 0
        best = max(best, cur)
    return best


def front_end_metrics(run: RunData, assoc: dict | None = None) -> dict:
    """The DESIGN ``front_end`` block of a rendered run (truth used, evaluation only).

    Label-based (a row is *labelled* when its left pixel lies within ASSOCIATION_TOL_PX of
    a labelled model corner, its right pixel on the same corner, and that corner is its
    track's majority corner):
    pixel_err_rms_px: RMS of |uv_detected − uv_label| over the labelled rows, left and
      right images together; split (:func:`_pixel_err_split`) into the part constant along
      each track (``pixel_err_track_offset_rms_px``) and the part that varies from frame to
      frame (``pixel_err_about_track_rms_px``);
    match_rate: labelled stereo matches / corners visible in both images, over all frames;
    unlabelled_point_rate: rows that are not labelled / all rows — information only: the
      front end legitimately tracks body-fixed points that are no labelled corner;
    sliding_point_rate: rows more than SLIDE_TOL_PX across the view from their track's
      median body point (:func:`across_view_offset_px`; no stated covariance enters) / all
      rows, and across_view_offset_rms_px, the RMS of that offset;
    triangulation_err_rms_mm: RMS of |p_cam − p_true_cam| over the labelled rows
      (``triangulation_nees_mean`` ≈ 3 when the stated covariance is right).
    Label-free (:func:`track_points`, true pose):
    false_match_rate: rows handed to the estimators that are false / all rows, a row being
      false when its body point is not its track's (Mahalanobis² from the track's weighted
      mean > χ²(3) 99.9 %) or its track's mean lies > SURFACE_TOL_M and > SURFACE_TOL_SIGMA σ
      off the target's mesh (``n_not_rigid``, ``n_off_surface`` rows of each kind);
    surface_distance_rms_mm: RMS distance of every row's body point to the mesh;
    frames_with_fewer_than_3_features and the longest such gap, track lengths in frames.
    windows: points per frame, false-match rate, pixel error (and its split, taken within
      the window) and short frames per phase of the run (:func:`_front_end_windows`).
    by_kind: the labelled rows per kind of model corner (:func:`_pixel_err_by_kind`).
    lighting: n_correct_points, pixel_err_rms_px and match_rate for corners lit by the sun,
      corners in shadow (``unlit``), of those the ones in sunlit frames (``self_shadow``),
      frames in eclipse and (:func:`near_glint`, the run's glints.npz)
      rows and corners near a glint in either image or away from any, and the same for a
      face in saturation (``near_saturated_face``, ``away_from_saturated_face``); for the
      eclipse frames and these also n_points and false_match_rate over all their rows.
    saturated_fraction: how much of the images the sensor clipped
      (:func:`saturated_fraction`); exposure_s: the images' exposures (:func:`exposure`),
      and each window's median.
    """
    meas, labels, scn = run.meas, run.labels, run.scn
    if assoc is None:
        assoc = associate_detections(meas, labels)
    cl, cr, tc = assoc["corner_left"], assoc["corner_right"], assoc["track_corner"]
    good = (cl >= 0) & (cr == cl) & (tc == cl)                      # labelled rows
    tp = track_points(run)
    false = ~tp.true_row
    off_surface = ~tp.valid_track[tp.track]
    across = across_view_offset_px(run, tp)
    slid = across > SLIDE_TOL_PX
    both = labels.vis_left & labels.vis_right
    n_visible = int(both.sum())
    matched = {(int(f), int(c)) for f, c in zip(meas["frame"][good], cl[good])}
    vis_pairs = {(int(f), int(c)) for f, c in zip(labels.frame[both], labels.corner[both])}
    # triangulation error of the correct rows
    tri_err, tri_nees = [], []
    frames = meas["frame"].astype(int)
    p_meas = np.column_stack([meas[f"{a}_cam"] for a in AXES])
    cov = _cov_from_meas(meas)
    for k in np.unique(frames[good]):
        rows = np.flatnonzero(good & (frames == k))
        trow = {c: v[k] for c, v in run.truth.items()}
        p_true = _true_points_cam(trow, scn, labels.p_body[assoc["label_row"][rows]])
        e = p_meas[rows] - p_true
        tri_err.append(e)
        tri_nees.append(nees(e, cov[rows]))
    tri_err = np.vstack(tri_err) if tri_err else np.zeros((0, 3))
    tri_nees = np.concatenate(tri_nees) if tri_nees else np.zeros(0)
    # features per frame handed to the estimators
    n_frames = len(run.truth["t"])
    if "n_features" in run.est:
        n_feat = run.est["n_features"]
    else:
        n_feat = np.bincount(frames, minlength=n_frames)
    few = np.asarray(n_feat) < 3
    ids = meas["id"].astype(int)
    pairs = np.unique(np.column_stack([ids, frames]), axis=0)           # (track, frame)
    lengths = np.unique(pairs[:, 0], return_counts=True)[1] if len(pairs) else np.zeros(0, int)
    glints = _read_glints(run)                    # read once: glints, faces, clipping
    clipped = _clipped_by_frame(run, glints)
    exposed = _exposure_by_frame(run)
    windows = _front_end_windows(run.truth["t"], frames, good, false, slid, n_feat, assoc,
                                 lambda rows: _pixel_err_split(meas, labels, assoc, rows),
                                 clipped, exposed)
    # lighting: the same figures for lit / unlit corners and for frames in eclipse
    eclipse = np.asarray(run.truth.get("eclipse", np.zeros(n_frames)), bool)
    lit_row = np.zeros(len(good), bool)
    lit_row[assoc["label_row"] >= 0] = labels.lit[assoc["label_row"][assoc["label_row"] >= 0]]
    # (name, rows, label rows, whether the row selection is label-free)
    row_ecl = eclipse[np.clip(frames, 0, n_frames - 1)]
    lab_ecl = eclipse[np.clip(labels.frame, 0, n_frames - 1)]
    phases = [("lit", lit_row, labels.lit, False),
              ("unlit", ~lit_row, ~labels.lit, False),
              ("self_shadow", ~lit_row & ~row_ecl, ~labels.lit & ~lab_ecl, False),
              ("eclipse_frames", row_ecl, lab_ecl, True)]
    # glints, then faces in saturation (larger saturated regions): a row near one in either
    # image; a visible corner near one in either image
    queries = [(frames, np.column_stack([meas["u_left"], meas["v_left"]]), "left"),
               (frames, np.column_stack([meas["u_right"], meas["v_right"]]), "right"),
               (labels.frame[both], labels.uv_left[both], "left"),
               (labels.frame[both], labels.uv_right[both], "right")]
    for what, name in (("glint", "glint"), ("face", "saturated_face")):
        near = near_glint(run, queries, what, glints)
        if near is not None:
            row_n = near[0] | near[1]
            lab_n = np.zeros(len(labels.frame), bool)
            lab_n[np.flatnonzero(both)] = near[2] | near[3]
            phases += [(f"near_{name}", row_n, lab_n, True),
                       (f"away_from_{name}", ~row_n, ~lab_n, True)]
    lighting = {}
    for name, row_sel, lab_sel, every_row in phases:
        g = good & row_sel
        vp = {(int(f), int(c)) for f, c in zip(labels.frame[both & lab_sel],
                                               labels.corner[both & lab_sel])}
        lighting[name] = {"n_correct_points": int(g.sum()),
                          "pixel_err_rms_px": _pixel_err_rms(assoc, g),
                          "match_rate": len(matched & vp) / len(vp) if vp else None}
        if every_row:                    # rows labelled or not: the false-match rate too
            lighting[name].update({
                "n_points": int(row_sel.sum()),
                "false_match_rate": float(false[row_sel].mean()) if row_sel.any() else None})
    return {
        "lighting": lighting,
        "saturated_fraction": saturated_fraction(run, clipped),
        "exposure_s": exposure(run, exposed),
        "pixel_err_rms_px": _pixel_err_rms(assoc, good),
        **_pixel_err_split(meas, labels, assoc, good),
        "match_rate": len(matched & vis_pairs) / n_visible if n_visible else None,
        "false_match_rate": float(false.mean()) if len(false) else None,
        "n_false_matches": int(false.sum()),
        "n_not_rigid": int((~tp.rigid).sum()),
        "n_off_surface": int(off_surface.sum()),
        "n_off_surface_tracks": int((~tp.valid_track).sum()),
        "unlabelled_point_rate": float((~good).mean()) if len(good) else None,
        "sliding_point_rate": float(slid.mean()) if len(slid) else None,
        "across_view_offset_rms_px": (float(np.sqrt(np.mean(across ** 2)))
                                      if len(across) else None),
        "slide_tol_px": SLIDE_TOL_PX,
        "n_points": int(len(false)),
        "surface_distance_rms_mm": (float(1e3 * np.sqrt(np.mean(tp.surface_dist ** 2)))
                                    if len(false) else None),
        "surface_distance_rms_true_mm": (float(1e3 * np.sqrt(np.mean(
            tp.surface_dist[tp.true_row] ** 2))) if tp.true_row.any() else None),
        "rigid_gate_chi2": RIGID_GATE_CHI2,
        "surface_tol_mm": 1e3 * SURFACE_TOL_M,
        "triangulation_err_rms_mm": (float(1e3 * np.sqrt((tri_err ** 2).sum(1).mean()))
                                     if len(tri_err) else None),
        "triangulation_err_rms_axis_mm": (1e3 * np.sqrt((tri_err ** 2).mean(0))).tolist()
        if len(tri_err) else None,
        "triangulation_nees_mean": float(np.mean(tri_nees)) if len(tri_nees) else None,
        "frames_with_fewer_than_3_features": int(few.sum()),
        "longest_gap_fewer_than_3_frames": _longest_run(few),
        "track_lengths": {"n_tracks": int(len(lengths)),
                          "mean": float(lengths.mean()) if len(lengths) else 0.0,
                          "median": float(np.median(lengths)) if len(lengths) else 0.0,
                          "max": int(lengths.max()) if len(lengths) else 0},
        "association_tol_px": ASSOCIATION_TOL_PX,
        "windows": windows,
        "by_kind": _pixel_err_by_kind(assoc, labels, good),
    }


def _pixel_err_rms(assoc: dict, rows: np.ndarray) -> float | None:
    """RMS [px] of the distance to the labelled corner over ``rows`` (mask), left and right
    images together; None without rows."""
    d2 = np.concatenate([assoc["dist_left"][rows] ** 2, assoc["dist_right"][rows] ** 2])
    return float(np.sqrt(d2.mean())) if len(d2) else None


def _pixel_err_split(meas: dict, labels: Labels, assoc: dict, rows: np.ndarray) -> dict:
    """The corner error of the labelled ``rows`` (mask) of tracks with at least
    SPLIT_MIN_ROWS of them, split per track and image into the mean error vector (constant
    along the track: a body point off its labelled vertex, which the map takes in as it is)
    and the rest (noise and slide from frame to frame, which the filters see):
    ``pixel_err_track_offset_rms_px`` and ``pixel_err_about_track_rms_px`` [px], left and
    right together, whose squares add up to the mean square over those rows, and
    ``pixel_err_split_row_share``, their share of the labelled rows (None without any)."""
    ids = meas["id"].astype(int)
    tracks, n = np.unique(ids[rows], return_counts=True)
    sel = rows & np.isin(ids, tracks[n >= SPLIT_MIN_ROWS])
    none = {"pixel_err_track_offset_rms_px": None, "pixel_err_about_track_rms_px": None,
            "pixel_err_split_row_share": 0.0 if rows.any() else None}
    if not sel.any():
        return none
    lr = assoc["label_row"][sel]
    _, track = np.unique(ids[sel], return_inverse=True)
    count = np.bincount(track)
    offset2, about2 = [], []
    for side in ("left", "right"):
        e = (np.column_stack([meas[f"u_{side}"][sel], meas[f"v_{side}"][sel]])
             - getattr(labels, f"uv_{side}")[lr])
        mean = np.column_stack([np.bincount(track, e[:, i]) for i in range(2)]) / count[:, None]
        offset2.append((mean[track] ** 2).sum(1))
        about2.append(((e - mean[track]) ** 2).sum(1))
    return {"pixel_err_track_offset_rms_px": float(np.sqrt(np.concatenate(offset2).mean())),
            "pixel_err_about_track_rms_px": float(np.sqrt(np.concatenate(about2).mean())),
            "pixel_err_split_row_share": float(sel.sum() / rows.sum())}


def _pixel_err_by_kind(assoc: dict, labels: Labels, rows: np.ndarray) -> dict:
    """Kind of model corner -> its labelled rows (mask ``rows``): how many, pixel error RMS
    (:func:`_pixel_err_rms`) and median [px] (left and right together) and its share of the
    mean square over all kinds (where the corner error sits); {} without kinds or rows."""
    if not labels.kinds or not rows.any():
        return {}
    kind = np.full(len(rows), "", dtype=object)
    kind[rows] = [labels.kinds.get(int(c), "unknown")
                  for c in labels.corner[assoc["label_row"][rows]]]
    d2 = assoc["dist_left"] ** 2 + assoc["dist_right"] ** 2
    total = d2[rows].sum()
    out = {}
    for k in sorted(set(kind[rows])):
        g = rows & (kind == k)
        out[k] = {"n_correct_points": int(g.sum()),
                  "pixel_err_rms_px": _pixel_err_rms(assoc, g),
                  "pixel_err_median_px": float(np.median(np.concatenate(
                      [assoc["dist_left"][g], assoc["dist_right"][g]]))),
                  "mean_square_share": float(d2[g].sum() / total) if total > 0 else 0.0}
    return out


def _front_end_windows(t: np.ndarray, frames: np.ndarray, good: np.ndarray, false: np.ndarray,
                       slid: np.ndarray, n_feat: np.ndarray, assoc: dict,
                       split: Callable[[np.ndarray], dict],
                       clipped: np.ndarray | None = None,
                       exposed: np.ndarray | None = None) -> list[dict]:
    """The front end's figures per phase of the run (where it loses points or matches):
    windows of the shortest FE_WINDOWS_S length that gives at most FE_MAX_WINDOWS.
    ``split`` (labelled rows mask -> :func:`_pixel_err_split`'s dict) splits each window's
    corner error over the tracks' rows within it: in which phase the error is a body point
    off its vertex and in which it moves from frame to frame.  ``clipped`` (frames, 2), the
    images' saturated fractions (:func:`_clipped_by_frame`), gives each window's share of
    saturated pixels (``saturated_fraction``, None without it); ``exposed`` (frames,), the
    exposures (:func:`_exposure_by_frame`), each window's median (``exposure_s``)."""
    t = np.asarray(t, float)
    if not len(t):
        return []
    span = float(t[-1] - t[0])
    w = next((x for x in FE_WINDOWS_S if span / x <= FE_MAX_WINDOWS), FE_WINDOWS_S[-1])
    n_win = max(1, int(np.ceil(span / w - 1e-9)))
    out = []
    for i in range(n_win):
        t0 = float(t[0] + i * w)
        in_f = (t >= t0 - 1e-9) & ((t < t0 + w - 1e-9) | (i == n_win - 1))   # last: to the end
        k = np.flatnonzero(in_f)
        if not len(k):
            continue
        rows = np.isin(frames, k)
        g = good & rows
        n = len(k)
        clip = clipped[k][np.isfinite(clipped[k]).all(axis=1)] if clipped is not None else []
        exp_k = exposed[k][np.isfinite(exposed[k])] if exposed is not None else []
        out.append({"t0_s": t0, "t1_s": float(min(t0 + w, t[-1])), "n_frames": int(n),
                    "saturated_fraction": float(np.mean(clip)) if len(clip) else None,
                    "exposure_s": float(np.median(exp_k)) if len(exp_k) else None,
                    "points_per_frame": float(rows.sum() / n),
                    "labelled_per_frame": float(g.sum() / n),
                    "false_match_rate": float(false[rows].mean()) if rows.any() else None,
                    "sliding_point_rate": float(slid[rows].mean()) if rows.any() else None,
                    "pixel_err_rms_px": _pixel_err_rms(assoc, g), **split(g),
                    "frames_with_fewer_than_3_features": int((np.asarray(n_feat)[k] < 3).sum())})
    return out


def _cov_from_meas(meas: dict) -> np.ndarray:
    """(R, 3, 3) [m²] per-row covariances from the cov_* columns of measurements.csv."""
    c = {k: meas[f"cov_{k}"] for k in ("xx", "xy", "xz", "yy", "yz", "zz")}
    return np.stack([np.stack([c["xx"], c["xy"], c["xz"]], -1),
                     np.stack([c["xy"], c["yy"], c["yz"]], -1),
                     np.stack([c["xz"], c["yz"], c["zz"]], -1)], -2)


# --------------------------------------------------------------------------- body-fixed tracks

@dataclass(frozen=True)
class TrackPoints:
    """Every measurement row brought into the body frame with the true pose (truth only).

    Rows (R,): ``ids`` track id; ``p_body`` (R, 3) [m] = R_body_from_cam (p_cam − p_com_cam);
    ``cov_body`` (R, 3, 3) [m²]; ``track`` index into the track arrays; ``d2_rigid``
    Mahalanobis² of the row from its track's mean with the row's own covariance;
    ``rigid`` d2_rigid ≤ RIGID_GATE_CHI2; ``surface_dist`` [m] row point to the mesh.
    Tracks (T,): ``track_ids``; ``mean_body`` (T, 3) [m] information-weighted mean of the
    track's rigid rows; ``cov_mean`` (T, 3, 3) [m²] its covariance; ``mean_surface_dist``
    [m] and ``mean_surface_sigma`` [m] (1σ of the mean along the mesh normal direction);
    ``on_surface`` (T,) bool; ``n_rigid`` (T,) rows of the track inside the gate.
    """

    ids: np.ndarray
    p_body: np.ndarray
    cov_body: np.ndarray
    track: np.ndarray
    d2_rigid: np.ndarray
    rigid: np.ndarray
    surface_dist: np.ndarray
    track_ids: np.ndarray
    mean_body: np.ndarray
    cov_mean: np.ndarray
    mean_surface_dist: np.ndarray
    mean_surface_sigma: np.ndarray
    on_surface: np.ndarray
    n_rigid: np.ndarray

    @property
    def valid_track(self) -> np.ndarray:
        """(T,) bool: a body-fixed physical point of the target (rigid rows, on the surface)."""
        return self.on_surface & (self.n_rigid > 0)

    @property
    def true_row(self) -> np.ndarray:
        """(R,) bool: the row is its track's body-fixed surface point (not a false match)."""
        return self.rigid & self.valid_track[self.track]

    def body_positions(self) -> dict[int, np.ndarray]:
        """Valid track id -> true body position (3,) [m] (its weighted mean)."""
        return {int(i): self.mean_body[j] for j, i in enumerate(self.track_ids)
                if self.valid_track[j]}


def _R_cam_from_body(truth: dict[str, np.ndarray], scn: Scenario) -> np.ndarray:
    """(K, 3, 3) true R_cam_from_body at every truth row."""
    q_b = np.column_stack([truth[f"q_body_from_eci_{a}"] for a in "wxyz"])
    q_c = np.column_stack([truth[f"q_chs_from_eci_{a}"] for a in "wxyz"])
    R_cb = (Rotation.from_quat(q_c, scalar_first=True)
            * Rotation.from_quat(q_b, scalar_first=True).inv()).as_matrix()
    return np.asarray(scn.camera.R_cam_from_chs, float) @ R_cb


def _weighted_track_means(p: np.ndarray, W: np.ndarray, track: np.ndarray, use: np.ndarray,
                          n_tracks: int) -> tuple[np.ndarray, np.ndarray]:
    """Information-weighted means (T, 3) and their covariances (T, 3, 3) over rows ``use``.

    mean = (Σ W_i)⁻¹ Σ W_i p_i with W_i = C_i⁻¹; a track without rows gets NaN.
    """
    A = np.zeros((n_tracks, 3, 3))
    b = np.zeros((n_tracks, 3))
    np.add.at(A, track[use], W[use])
    np.add.at(b, track[use], np.einsum("nij,nj->ni", W[use], p[use]))
    mean = np.full((n_tracks, 3), np.nan)
    cov = np.full((n_tracks, 3, 3), np.nan)
    has = np.bincount(track[use], minlength=n_tracks) > 0
    if has.any():
        cov[has] = np.linalg.inv(A[has])
        mean[has] = np.einsum("nij,nj->ni", cov[has], b[has])
    return mean, cov


def target_surface(scn: Scenario):
    """The target's mesh (trimesh.Trimesh, body frame [m]) rebuilt from the scenario."""
    from scenes.target import build_target
    return build_target(scn.target.model, scn.target.features).combined()


def track_points(run: RunData) -> TrackPoints:
    """Body coordinates of every measurement row and the body-fixed test of every track.

    A track's true body point is the information-weighted mean of its rows' body points
    (true pose).  Rows whose Mahalanobis² from that mean (own covariance) exceeds the
    χ²(3) 99.9 % gate are not the same physical point; the mean is re-taken over the rows
    inside the gate (RIGID_ITERATIONS times, a track with no row inside keeps none).  A
    track whose mean lies more than SURFACE_TOL_M and SURFACE_TOL_SIGMA σ off the target's
    mesh is no point of the target (reflection, shadow, background).  Cached on ``run``.
    """
    if run.tracks is not None:
        return run.tracks
    meas = run.meas
    frames = meas["frame"].astype(int)
    R_cb = _R_cam_from_body(run.truth, run.scn)[frames]
    p_com = np.column_stack([run.truth[f"p_com_cam_{a}_m"] for a in AXES])[frames]
    p_cam = np.column_stack([meas[f"{a}_cam"] for a in AXES])
    p_body = np.einsum("nji,nj->ni", R_cb, p_cam - p_com)               # R_cbᵀ (p − p_com)
    cov_body = np.swapaxes(R_cb, 1, 2) @ _cov_from_meas(meas) @ R_cb
    W = np.linalg.inv(cov_body)
    track_ids, track = np.unique(meas["id"].astype(int), return_inverse=True)
    T = len(track_ids)
    use = np.ones(len(track), bool)
    for _ in range(RIGID_ITERATIONS):
        mean, cov_mean = _weighted_track_means(p_body, W, track, use, T)
        d = p_body - mean[track]
        d2 = np.einsum("ni,nij,nj->n", d, W, d)
        new = np.nan_to_num(d2, nan=np.inf) <= RIGID_GATE_CHI2
        if np.array_equal(new, use):
            break
        use = new
    n_rigid = np.bincount(track[use], minlength=T)
    mesh = target_surface(run.scn)
    row_dist = np.abs(mesh.nearest.on_surface(p_body)[1]) if len(p_body) else np.zeros(0)
    ok = np.all(np.isfinite(mean), axis=1)
    m_dist = np.full(T, np.nan)
    m_sig = np.full(T, np.nan)
    if ok.any():
        closest, dist, _ = mesh.nearest.on_surface(mean[ok])
        n = mean[ok] - closest
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        m_dist[ok] = dist
        m_sig[ok] = np.sqrt(np.einsum("ni,nij,nj->n", n, cov_mean[ok], n))
    on_surface = ok & ~((m_dist > SURFACE_TOL_M) & (m_dist > SURFACE_TOL_SIGMA * m_sig))
    run.tracks = TrackPoints(ids=track_ids[track], p_body=p_body, cov_body=cov_body, track=track,
                             d2_rigid=d2, rigid=new, surface_dist=row_dist, track_ids=track_ids,
                             mean_body=mean, cov_mean=cov_mean, mean_surface_dist=m_dist,
                             mean_surface_sigma=m_sig, on_surface=on_surface, n_rigid=n_rigid)
    return run.tracks


def across_view_offset_px(run: RunData, tp: TrackPoints) -> np.ndarray:
    """(R,) [px] how far each row lies across the line of sight from its track's point.

    The track's point is the component-wise median of its rows' body points (true pose,
    :func:`track_points`), robust to a track that steps to a neighbouring junction part
    of the way.  Both are brought into the left camera with the row's frame's true pose and
    projected, ``f_px · ‖(x, y)/z − (x̄, ȳ)/z̄‖``: the offset in the image, in which the
    triangulation's depth error has no part.  No stated covariance enters, so front ends
    whose covariances differ compare fairly on it (notes §34: at 2048² the stated σ was
    2.5× wide, so the χ² false-match test passed rows that had slid).  A track of one row
    has offset 0.
    """
    from pipeline.rig import StereoRig
    meas = run.meas
    if not len(tp.track):
        return np.zeros(0)
    order = np.argsort(tp.track, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(tp.track[order]) != 0])
    med = np.empty((len(tp.track_ids), 3))
    for grp in np.split(order, starts[1:]):
        med[tp.track[grp[0]]] = np.median(tp.p_body[grp], axis=0)
    frames = meas["frame"].astype(int)
    R_cb = _R_cam_from_body(run.truth, run.scn)[frames]
    p_com = np.column_stack([run.truth[f"p_com_cam_{a}_m"] for a in AXES])[frames]
    q = np.einsum("nij,nj->ni", R_cb, med[tp.track]) + p_com
    p = np.column_stack([meas[f"{a}_cam"] for a in AXES])
    f_px = StereoRig.from_config(run.scn.camera, run.scn.render.resolution_px).focal_px
    return f_px * np.linalg.norm(p[:, :2] / p[:, 2:] - q[:, :2] / q[:, 2:], axis=1)


def frame_as_built(run: RunData, tp: TrackPoints) -> tuple[np.ndarray, np.ndarray]:
    """R_feat0_from_body (3, 3) and the feat0 origin in body (3,) [m]: the true Σf,0.

    The back end built Σf,0 by TRIAD (eq. 2) on the three ``frame_ids`` as measured on one
    frame (``feat0_t_s`` in feature_map.json; older maps: the first frame with all three
    rows), and every map coordinate is relative to that frame.  Its true pose is the same
    TRIAD on those rows brought into the body with that frame's true pose
    (``TrackPoints.p_body``): no estimate enters, so every run on the same measurements
    shares it.  Raises ValueError when the map names no frame or its rows are missing.
    """
    ids = [int(i) for i in run.fmap.get("frame_ids") or []]
    if len(ids) != 3:
        raise ValueError(f"{run.run_dir}/feature_map.json: no feature frame Σf,0 was "
                         f"established")
    t0 = run.fmap.get("feat0_t_s")
    frames = run.meas["frame"].astype(int)
    if t0 is None:
        has = [set(frames[tp.ids == i]) for i in ids]
        common = sorted(has[0] & has[1] & has[2])
        if not common:
            raise ValueError(f"{run.run_dir}: no frame of measurements.csv holds all of "
                             f"the frame ids {ids}; cannot rebuild Σf,0")
        k0 = common[0]
    else:
        k0 = int(np.argmin(np.abs(run.truth["t"] - float(t0))))
    rows = [np.flatnonzero((frames == k0) & (tp.ids == i)) for i in ids]
    if any(len(r) != 1 for r in rows):
        raise ValueError(f"{run.run_dir}: measurements.csv frame {k0} (t = {t0} s) does not "
                         f"hold one row for each frame id {ids}; cannot rebuild Σf,0 — was "
                         f"feature_map.json written from these measurements?")
    p1, p2, p3 = (tp.p_body[r[0]] for r in rows)
    return triad_R_frame_from_x(p1, p2, p3), p1


def frame_from_tracks(run: RunData, tp: TrackPoints) -> tuple[np.ndarray, np.ndarray]:
    """R_feat0_from_body (3, 3) and the feat0 origin in body (3,) [m] the final map stands in.

    The weighted least-squares rigid fit (Wahba / Kabsch, ``Rotation.align_vectors``) of the
    back end's map (points_feat0_m) to the true body points of the same track ids
    (:func:`track_points`; valid tracks only), weights 1 / trace(cov of the track mean).
    No labels are used.  Against :func:`frame_as_built` it gives how far the map as a whole
    has turned from Σf,0 by the end.  Raises ValueError with fewer than 3 common points.
    """
    pts = {int(k): np.asarray(v, float) for k, v in (run.fmap.get("points_feat0_m") or {}).items()}
    body = tp.body_positions()
    common = [i for i in pts if i in body]
    if len(common) < 3:
        raise ValueError(f"{run.run_dir}: fewer than 3 mapped features are body-fixed "
                         f"points of the target; cannot relate Σf,0 to the body frame")
    j = {int(i): k for k, i in enumerate(tp.track_ids)}
    w = np.array([1.0 / np.trace(tp.cov_mean[j[i]]) for i in common])
    F = np.array([pts[i] for i in common])
    B = np.array([body[i] for i in common])
    f0, b0 = w @ F / w.sum(), w @ B / w.sum()
    rot, _ = Rotation.align_vectors(F - f0, B - b0, weights=w)        # maps body -> feat0
    R_fb = rot.as_matrix()
    return R_fb, b0 - R_fb.T @ f0


# --------------------------------------------------------------------------- truth in tgt

@dataclass(frozen=True)
class TargetTruth:
    """The truth expressed in the filters' frames, at the estimates' times.

    R_feat0_from_body : (3, 3); q_tgt_from_eci : (N, 4); omega_tgt : (N, 3) [rad/s];
    rho, rhodot : (N, 3) [m], [m/s] target LVLH; b_tgt : (3,) [m]; ratios_tgt : (5,);
    ratios_body : (5,); p_origin_body : (3,) [m] the feat0 origin feature in body.
    """

    R_feat0_from_body: np.ndarray
    q_tgt_from_eci: np.ndarray
    omega_tgt: np.ndarray
    rho: np.ndarray
    rhodot: np.ndarray
    b_tgt: np.ndarray
    ratios_tgt: np.ndarray
    ratios_body: np.ndarray
    p_origin_body: np.ndarray


def _has_tracks(run: RunData) -> bool:
    return run.mode == "rendered" and run.meas is not None and len(run.meas["t"]) > 0


def frame_body_positions(run: RunData, assoc: dict | None = None) -> dict[int, np.ndarray]:
    """Feature id (as the back end names it) -> true body position [m].

    Synthetic mode: the ids are the Table 2 ids.  Rendered mode: each body-fixed track's
    weighted mean body point (:func:`track_points`, no labels).  Rendered without any
    measurement: the track ids mapped to labelled corners by :func:`associate_detections`.
    """
    if _has_tracks(run):
        return track_points(run).body_positions()
    if run.mode != "rendered" or run.labels is None or run.meas is None:
        return run.scn.target.feature_positions()
    if assoc is None:
        assoc = associate_detections(run.meas, run.labels)
    corners = run.labels.body_positions()
    return {tid: corners[c] for tid, c in assoc["track_map"].items() if c in corners}


def truth_in_target_axes(run: RunData, body_pos: dict[int, np.ndarray],
                         frame: tuple[np.ndarray, np.ndarray] | None = None) -> TargetTruth:
    """Bring the truth into the filters' frames (see the module docstring).

    ``frame`` (R_feat0_from_body, feat0 origin in body [m]) given: the true Σf,0 as already
    built (rendered mode, :func:`frame_as_built`); else TRIAD on ``body_pos``.
    """
    ids = [int(i) for i in run.fmap["frame_ids"]]
    missing = [i for i in ids if i not in body_pos]
    if frame is not None:
        R_fb, p1 = frame
    elif len(ids) != 3:
        # no Σf,0 was ever established (fewer than three features mapped): only ρ, ρ̇ and
        # the front end can be evaluated
        R_fb, p1 = np.full((3, 3), np.nan), np.full(3, np.nan)
        run.warnings.append("feature_map.json: no feature frame Σf,0 was established; "
                            "attitude, b and inertia metrics unavailable")
    elif not missing:
        p1, p2, p3 = (body_pos[i] for i in ids)
        R_fb = triad_R_frame_from_x(p1, p2, p3)                       # eq. (2), in body
    else:
        try:
            R_fb, p1 = _frame_from_map(run, body_pos)
            run.warnings.append(f"feature_map.json: frame ids {missing} match no model "
                                f"corner; Σf,0 truth taken from a fit of the map instead")
        except ValueError as exc:
            # rendered mode with too few detections on labelled corners: only ρ, ρ̇ and the
            # front end can be evaluated; everything in Σf,0 axes is left NaN (null)
            R_fb, p1 = np.full((3, 3), np.nan), np.full(3, np.nan)
            run.warnings.append(f"{exc}; attitude, b and inertia metrics unavailable")
    idx = _truth_index(run.truth["t"], run.est["t"])
    T = {k: v[idx] for k, v in run.truth.items()}
    q_be = np.column_stack([T[f"q_body_from_eci_{a}"] for a in "wxyz"])
    if np.all(np.isfinite(R_fb)):
        R_te = Rotation.from_matrix(R_fb) * Rotation.from_quat(q_be, scalar_first=True)
        q_te = R_te.as_quat(scalar_first=True)
    else:
        q_te = np.full((len(idx), 4), np.nan)
    w_b = np.column_stack([T[f"omega_body_{a}_rad_s"] for a in AXES])
    J = run.scn.target.inertia
    com_feat0 = R_fb @ (np.zeros(3) - p1)                             # true CoM in feat0
    b = np.asarray(run.fmap["assumed_com_feat0_m"], float) - com_feat0
    return TargetTruth(R_feat0_from_body=R_fb, q_tgt_from_eci=q_te, omega_tgt=w_b @ R_fb.T,
                       rho=np.column_stack([T[f"rho_{a}_m"] for a in AXES]),
                       rhodot=np.column_stack([T[f"rhodot_{a}_m_s"] for a in AXES]),
                       b_tgt=b, ratios_tgt=matrix_to_ratios(R_fb @ J @ R_fb.T),
                       ratios_body=matrix_to_ratios(J), p_origin_body=np.asarray(p1, float))


def _frame_from_map(run: RunData, body_pos: dict[int, np.ndarray]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """R_feat0_from_body (3, 3) and the feat0 origin in body (3,) [m] fitted to the map.

    Least-squares rigid fit (Wahba, via Rotation.align_vectors) of the mapped points
    (points_feat0_m) to the true body positions of the corners their tracks stand for.
    """
    pts = {int(k): np.asarray(v, float) for k, v in (run.fmap.get("points_feat0_m") or {}).items()}
    common = [i for i in pts if i in body_pos]
    if len(common) < 3:
        raise ValueError(f"{run.run_dir}: fewer than 3 mapped features match a model corner; "
                         f"cannot relate Σf,0 to the body frame")
    F = np.array([pts[i] for i in common])
    B = np.array([body_pos[i] for i in common])
    f0, b0 = F.mean(axis=0), B.mean(axis=0)
    rot, _ = Rotation.align_vectors(F - f0, B - b0)                  # maps body -> feat0
    R_fb = rot.as_matrix()
    return R_fb, b0 - R_fb.T @ f0


def _truth_index(t_truth: np.ndarray, t_est: np.ndarray, tol_s: float = 1e-6) -> np.ndarray:
    """(N,) index of the truth sample at each estimate time (must agree within tol_s)."""
    j = np.clip(np.searchsorted(t_truth, t_est - tol_s), 0, len(t_truth) - 1)
    if np.any(np.abs(t_truth[j] - t_est) > tol_s):
        bad = float(t_est[np.argmax(np.abs(t_truth[j] - t_est))])
        raise RunFileError(f"estimates.csv time {bad} s has no truth sample in truth.csv "
                           f"(were they written by two runs?); re-run the run")
    return j


# --------------------------------------------------------------------------- error series

@dataclass
class Series:
    """Error time series of a run (for metrics and figures); angles in rad, SI units.

    t : (N,) [s]; triad_err, quest_err, rigid_err : (N, 3) [rad] (rigid: NaN in runs
    written before the column existed); pos_err, vel_err, b_err : (N, 3)
    [m], [m/s], [m]; b_est : (N, 3) [m]; *_sig : (N, 3) 1σ from the filter; kf_nees : (N,);
    rot[f] for f in ekf, ukf: dict att_err, att_sig, omega_err, omega_sig (N, 3), ratios,
    ratios_sig (N, 5) in tgt axes, nees (N,), nis (N,), err_state (N, 11) the error in the
    filter's own error state [δθ, δω, δI] (what nees tests).
    """

    t: np.ndarray
    truth: TargetTruth
    triad_err: np.ndarray
    quest_err: np.ndarray
    rigid_err: np.ndarray
    pos_err: np.ndarray
    vel_err: np.ndarray
    b_est: np.ndarray
    b_err: np.ndarray
    pos_sig: np.ndarray
    vel_sig: np.ndarray
    b_sig: np.ndarray
    kf_nees: np.ndarray
    kf_nis: np.ndarray
    rot: dict[str, dict[str, np.ndarray]]
    n_features: np.ndarray

    @property
    def kf_err_state(self) -> np.ndarray:
        """(N, 9) the KF's error state [ρ̂ − ρ, ρ̂̇ − ρ̇, b̂ − b] (what kf_nees tests)."""
        return np.hstack([self.pos_err, self.vel_err, self.b_err])


def error_series(run: RunData, tt: TargetTruth) -> Series:
    """Every estimate of estimates.csv minus the truth in the same frame."""
    E, w = run.est, run.warnings
    c3 = lambda p, s="": _cols(E, [f"{p}_{a}{s}" for a in AXES], w, "estimates.csv")
    quat = lambda p: _cols(E, [f"{p}_q_{a}" for a in "wxyz"], w, "estimates.csv")
    n = len(E["t"])
    rho, rhodot, b = c3("kf_rho"), c3("kf_rhodot"), c3("kf_b")
    pos_err, vel_err, b_err = rho - tt.rho, rhodot - tt.rhodot, b - tt.b_tgt
    cov = run.cov or {}
    kf_nees = np.full(n, np.nan)
    if "P_kf" in cov and len(cov["P_kf"]) == n:
        kf_nees = nees(np.hstack([pos_err, vel_err, b_err]), cov["P_kf"])
    rot = {}
    for f in FILTERS:
        att_err = attitude_errors(quat(f), tt.q_tgt_from_eci)
        om_err = c3(f"{f}_omega") - tt.omega_tgt
        ratios = _cols(E, [f"{f}_{r}" for r in RATIO_NAMES], w, "estimates.csv")
        nees_f = np.full(n, np.nan)
        key = f"P_{f}"
        # the filters' error state (estimators/rotational.py): q_true = q̂ ⊗ exp(δθ) on
        # q_eci_from_tgt, i.e. δθ = attitude_error(q̂_tgt_from_eci, q_tgt_from_eci), with
        # δω = ω − ω̂ and δI = I − Î: truth minus estimate for the rate and the ratios
        err_state = np.hstack([att_err, -om_err, -(ratios - tt.ratios_tgt)])
        if key in cov and len(cov[key]) == n:
            nees_f = nees(err_state, cov[key])
        rot[f] = {"att_err": att_err, "att_sig": c3(f"{f}_sig_att"), "omega_err": om_err,
                  "err_state": err_state,
                  "omega_sig": c3(f"{f}_sig_omega"), "ratios": ratios,
                  "ratios_sig": _cols(E, [f"{f}_sig_{r}" for r in RATIO_NAMES], w,
                                      "estimates.csv"),
                  "nees": nees_f, "nis": E.get(f"{f}_nis", np.full(n, np.nan))}
    return Series(t=E["t"], truth=tt, triad_err=attitude_errors(quat("triad"), tt.q_tgt_from_eci),
                  quest_err=attitude_errors(quat("quest"), tt.q_tgt_from_eci),
                  rigid_err=(attitude_errors(quat("rigid"), tt.q_tgt_from_eci)
                             if "rigid_q_w" in E else np.full((n, 3), np.nan)),
                  pos_err=pos_err, vel_err=vel_err, b_est=b, b_err=b_err,
                  pos_sig=c3("kf_sig_rho"), vel_sig=c3("kf_sig_rhodot"), b_sig=c3("kf_sig_b"),
                  kf_nees=kf_nees, kf_nis=E.get("kf_nis", np.full(n, np.nan)), rot=rot,
                  n_features=E.get("n_features", np.full(n, np.nan)))


def run_series(run_dir: str | Path) -> tuple[RunData, Series, dict | None]:
    """Load a run and compute its error series; returns (run, series, association)."""
    run = load_run(run_dir)
    assoc = None
    if run.mode == "rendered" and run.labels is not None and run.meas is not None:
        assoc = associate_detections(run.meas, run.labels)
    if _has_tracks(run):
        tp = track_points(run)
        try:
            try:
                frame = frame_as_built(run, tp)
            except ValueError as exc:
                frame = frame_from_tracks(run, tp)       # raises too with < 3 body points
                run.warnings.append(f"{exc}; Σf,0 truth taken from a fit of the map instead")
        except ValueError as exc:
            # only ρ, ρ̇ and the front end can be evaluated; everything in Σf,0 axes is NaN
            frame = (np.full((3, 3), np.nan), np.full(3, np.nan))
            run.warnings.append(f"{exc}; attitude, b and inertia metrics unavailable")
        tt = truth_in_target_axes(run, tp.body_positions(), frame)
    else:
        tt = truth_in_target_axes(run, frame_body_positions(run, assoc))
    return run, error_series(run, tt), assoc


# --------------------------------------------------------------------------- metrics

def _nanmax_abs(x: np.ndarray) -> list[float] | None:
    x = np.abs(x[np.all(np.isfinite(x), axis=1)])
    return x.max(axis=0).tolist() if len(x) else None


def _nanmean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else None


def robust_std(e: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """1 / Φ⁻¹(3/4) ≈ 1.4826 × the median absolute deviation of ``e``: the σ of a Gaussian,
    untouched by a few outliers (single frames with few points can set the sample σ)."""
    med = np.median(e, axis=axis, keepdims=True)
    r = 1.482602218505602 * np.median(np.abs(e - med), axis=axis)
    return float(r) if axis is None else r


def _std_deg(err: np.ndarray) -> dict:
    ok = np.all(np.isfinite(err), axis=1)
    d = np.rad2deg(err[ok])
    if len(d) < 2:
        return {"std_deg": None, "robust_std_deg": None, "mean_deg": None,
                "n_frames": int(len(d))}
    return {"std_deg": d.std(axis=0, ddof=1).tolist(),
            "robust_std_deg": robust_std(d, axis=0).tolist(),
            "mean_deg": d.mean(axis=0).tolist(),
            "max_abs_deg": np.abs(d).max(axis=0).tolist(), "n_frames": int(len(d))}


def converged_time(t: np.ndarray, err: list[np.ndarray], tol: list[float]) -> float | None:
    """Earliest t after which every axis of every err[i] (N, 3) stays within tol[i].

    None if the last sample is already outside (never converged); non-finite samples count
    as outside.
    """
    inside = np.ones(len(t), bool)
    for e, tl in zip(err, tol):
        inside &= np.all(np.abs(np.nan_to_num(e, nan=np.inf)) <= tl, axis=1)
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(t[0]) if len(outside) == 0 else float(t[outside[-1] + 1])


def window_in_run(lo: float, hi: float, t: np.ndarray) -> list[float] | None:
    """The part of the evaluation window [lo, hi] [s] the run's samples ``t`` cover:
    [first sample ≥ lo, last sample ≤ hi], or None when fewer than two lie in it (a run
    that ends before the window starts, or at its first sample)."""
    t = np.asarray(t, float)
    inside = t[(t >= lo) & (t <= hi)]
    return [float(inside[0]), float(inside[-1])] if len(inside) >= 2 else None


def window_mask(lo: float, hi: float, t: np.ndarray) -> np.ndarray:
    """(N,) bool: the samples of ``t`` in [lo, hi] [s], none when fewer than two are (a
    window of one sample is no window: :func:`window_in_run`)."""
    t = np.asarray(t, float)
    mask = (t >= lo) & (t <= hi)
    return mask if mask.sum() >= 2 else np.zeros(len(t), bool)


def window_cut_short(lo: float, hi: float, t: np.ndarray) -> bool:
    """Whether the run's samples ``t`` start after [lo, hi] begins or end before it ends, by
    more than a step: its window figures are then of part of the window."""
    t = np.asarray(t, float)
    t = t[np.isfinite(t)]
    if len(t) < 2:
        return False
    step = float(np.median(np.diff(t)))
    return bool(lo < t[0] - step or (np.isfinite(hi) and hi > t[-1] + step))


WINDOW_NOT_REACHED = ", or at its first sample: its "   # marks that warning (cli.run)


def _window_warnings(run: RunData, s: Series) -> list[str]:
    """One sentence per evaluation window the run does not reach, or covers only in part
    (its figures are then of that part)."""
    ev, t = run.scn.evaluation, np.asarray(s.t, float)
    if not len(t):
        return []
    out = []
    for key, (lo, hi), what in (
            ("evaluation.convergence_s", (ev.convergence_s, np.inf), "translation"),
            ("evaluation.rotation_window_s", tuple(ev.rotation_window_s), "attitude and rate"),
            ("evaluation.inertia_window_s", tuple(ev.inertia_window_s), "inertia-ratio")):
        got = window_in_run(lo, hi, t)
        span = f"{lo:g} s" if not np.isfinite(hi) else f"{lo:g}–{hi:g} s"
        if got is None:
            out.append(f"the run ({t[0]:g}–{t[-1]:g} s) ends before {key} ({span}) starts"
                       f"{WINDOW_NOT_REACHED}{what} metrics are empty (the figures show the "
                       f"whole run)")
        elif window_cut_short(lo, hi, t):
            out.append(f"{key} is {span} but the run ends at {t[-1]:g} s: its {what} "
                       f"metrics and figures are of {got[0]:g}–{got[1]:g} s only")
    return out


def _never_started(run: RunData, s: Series) -> list[str]:
    """A sentence when the rotational filters never produced an estimate (rendered: the
    start-up fit never had two attitudes to bridge, notes §33), naming what the front end
    and the rigid fit had."""
    def ran(col):                        # the estimates, not their errors (the truth's
        v = run.est.get(col)             # frame may be what is missing)
        return v is not None and np.isfinite(np.asarray(v, float)).any()
    none = [f.upper() for f in FILTERS if not ran(f"{f}_q_w")]
    if not none:
        return []
    n = len(s.t)
    fit = int(np.isfinite(np.asarray(run.est.get("rigid_q_w", np.full(n, np.nan)),
                                     float)).sum())
    feats = np.asarray(s.n_features, float)
    n3 = int(np.sum(feats >= 3))
    w, h = run.scn.render.resolution_px or run.scn.camera.resolution_px   # (None: the camera's)
    fix = ("no frame held 3 features: is the target in the images? (orbit.chaser against "
           "orbit.target, camera.R_cam_from_chs, render.resolution_px)" if n3 == 0 else
           "a longer run, or another seed, lets the start-up fit see the target turn")
    if n3 == 0 and run.mode == "rendered" and min(w, h) < MIN_MEASURED_RESOLUTION_PX:
        fix = (f"no frame held 3 features: at render.resolution_px = [{w}, {h}] the target's "
               f"corners are too few pixels apart to find; {MIN_MEASURED_RESOLUTION_PX}² is "
               f"the least the front end was measured at, 384² the least for figures (notes "
               f"§37)")
    return [f"the {' and the '.join(none)} never started: no attitude estimate in {n} "
            f"frames (the rigid-body attitude held in {fit} of them, ≥ 3 features in "
            f"{n3}); their figures are empty — {fix}"]


MIN_MEASURED_RESOLUTION_PX = 192     # the smallest image side the front end was measured at


def _translation_metrics(s: Series, scn: Scenario) -> dict:
    conv_s = scn.evaluation.convergence_s
    win = window_mask(conv_s, np.inf, s.t)
    conv = converged_time(s.t, [s.pos_err, s.vel_err, s.b_err],
                          [CONVERGED_POS_MM * 1e-3, CONVERGED_VEL_MM_S * 1e-3,
                           CONVERGED_COM_MM * 1e-3])
    e = s.kf_err_state[win]
    sig = np.hstack([s.pos_sig, s.vel_sig, s.b_sig])[win]
    ok = np.isfinite(e) & np.isfinite(sig)
    def scale(x, k):
        if x is None or not np.all(np.isfinite(x)):
            return None
        return (np.asarray(x) * k).tolist()
    # eq. (17) sees C_t^o b: the part of b along the (nearly fixed) spin axis barely rotates,
    # so it is weakly observable — split the final mass-centre error along / across it
    fin = np.all(np.isfinite(s.truth.omega_tgt), axis=1)
    w_mean = s.truth.omega_tgt[fin].mean(axis=0) if fin.any() else np.full(3, np.nan)
    spin = w_mean / np.linalg.norm(w_mean) if fin.any() else np.full(3, np.nan)
    b_last = s.b_err[-1]
    along = float(b_last @ spin)
    perp = float(np.linalg.norm(b_last - along * spin))
    return {
        "com_err_final_along_spin_mm": 1e3 * abs(along),
        "com_err_final_across_spin_mm": 1e3 * perp,
        "spin_axis_tgt": spin.tolist(),
        "position_err_max_mm": scale(_nanmax_abs(s.pos_err[win]), 1e3),
        "velocity_err_max_mm_s": scale(_nanmax_abs(s.vel_err[win]), 1e3),
        "com_err_mm": scale(_nanmax_abs(s.b_err[win]), 1e3),
        "com_err_final_mm": scale(s.b_err[-1], 1e3),
        "com_est_final_mm": scale(s.b_est[-1], 1e3),
        "com_true_mm": scale(s.truth.b_tgt, 1e3),
        "converged_s": conv,
        "converged_tolerances": {"position_mm": CONVERGED_POS_MM,
                                 "velocity_mm_s": CONVERGED_VEL_MM_S, "com_mm": CONVERGED_COM_MM},
        "inside_3sigma_frac": float(np.mean(np.abs(e[ok]) <= 3 * sig[ok])) if ok.any() else None,
        "window_s": window_in_run(conv_s, np.inf, s.t),
        "nees_mean": _nanmean(s.kf_nees[win]),
        "nees_dof": 9,
        "nis_mean": _nanmean(np.asarray(s.kf_nis)[win]),
        "nis_dof": 3,
    }


def _rotation_metrics(s: Series, scn: Scenario, f: str) -> dict:
    r = s.rot[f]
    lo, hi = scn.evaluation.rotation_window_s
    win = window_mask(lo, hi, s.t)
    ilo, ihi = scn.evaluation.inertia_window_s
    iwin = window_mask(ilo, ihi, s.t)
    ratios = r["ratios"][iwin]
    ratios = ratios[np.all(np.isfinite(ratios), axis=1)]
    deg = lambda x: None if x is None else np.rad2deg(x).tolist()
    out = {"attitude_err_max_deg": deg(_nanmax_abs(r["att_err"][win])),
           "omega_err_max_deg_s": deg(_nanmax_abs(r["omega_err"][win])),
           "inertia_ratios": None,
           "inertia_ratios_true": (dict(zip(RATIO_NAMES, s.truth.ratios_tgt.tolist()))
                                   if np.all(np.isfinite(s.truth.ratios_tgt)) else None),
           "nees_mean": _nanmean(r["nees"][win]), "nees_dof": 11,
           "nis_mean": _nanmean(np.asarray(r["nis"])[win]), "nis_dof": 3,
           "window_s": window_in_run(lo, hi, s.t),
           "inertia_window_s": window_in_run(ilo, ihi, s.t)}
    if len(ratios) and np.all(np.isfinite(s.truth.R_feat0_from_body)):
        mean = ratios.mean(axis=0)
        # Table 3 in body axes: rotate the estimated matrix back, J_b = Rᵀ J_f R
        body = rotate_ratios(mean, s.truth.R_feat0_from_body.T)
        out.update({
            "inertia_ratios": dict(zip(RATIO_NAMES, mean.tolist())),
            "inertia_ratio_err_max": dict(zip(RATIO_NAMES, np.abs(
                ratios - s.truth.ratios_tgt).max(axis=0).tolist())),
            "inertia_ratios_body": dict(zip(RATIO_NAMES, body.tolist())),
            "inertia_ratios_body_true": dict(zip(RATIO_NAMES, s.truth.ratios_body.tolist())),
        })
    return out


def _intervals(t: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    """[[t_first, t_last], …] of the runs of True in ``mask`` over the samples ``t``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    return [[float(t[a]), float(t[b - 1])] for a, b in zip(edges[::2], edges[1::2])]


def eclipse_metrics(run: RunData, s: Series) -> dict | None:
    """The estimators in and out of the Earth's shadow (truth's ``eclipse`` flag); None when
    the run never enters it.

    intervals_s: the eclipse intervals; earthshine: whether anything lights the target in
    them.  Per phase (sunlit, eclipse), over the rotation window's frames of that phase: the
    features per frame and, per filter (ekf, ukf), the attitude error RMS [deg] (of its
    norm) and max per axis and the rate error RMS [deg/s]; kf: the position and
    mass-centre error RMS [mm] (of the norm) after ``convergence_s``.
    """
    if "eclipse" not in run.truth:
        return None
    ecl = np.asarray(run.truth["eclipse"], bool)[_truth_index(run.truth["t"], s.t)]
    if not ecl.any():
        return None
    lo, hi = run.scn.evaluation.rotation_window_s
    rot_win = (s.t >= lo) & (s.t <= hi)
    kf_win = s.t >= run.scn.evaluation.convergence_s

    def rms(e, sel, k):
        e = e[sel & np.all(np.isfinite(e), axis=1)]
        return float(k * np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) if len(e) else None

    out = {"intervals_s": _intervals(s.t, ecl), "n_frames": int(ecl.sum()),
           "earthshine": bool(run.scn.environment.earthshine)}
    for phase, sel in (("sunlit", ~ecl), ("eclipse", ecl)):
        block = {"n_frames_rotation_window": int((sel & rot_win).sum()),
                 "features_per_frame": _nanmean(np.asarray(s.n_features, float)[sel & rot_win])}
        for f in FILTERS:
            r = s.rot[f]
            mx = _nanmax_abs(r["att_err"][sel & rot_win])
            block[f] = {"attitude_err_rms_deg": rms(r["att_err"], sel & rot_win, np.rad2deg(1)),
                        "attitude_err_max_deg": None if mx is None else np.rad2deg(mx).tolist(),
                        "omega_err_rms_deg_s": rms(r["omega_err"], sel & rot_win, np.rad2deg(1))}
        block["kf"] = {"position_err_rms_mm": rms(s.pos_err, sel & kf_win, 1e3),
                       "com_err_rms_mm": rms(s.b_err, sel & kf_win, 1e3)}
        out[phase] = block
    return out


def eq17_residual_at_truth(run: RunData, s: Series) -> np.ndarray | None:
    """(N, 3) [m] residual of the KF measurement eq. (17) evaluated with the true state.

    z_k = mean_i(C r_i − ρ_i) from measurements.csv and the back end's feature map, with
    the *true* C = R_lvlh_from_tgt (C_o^o' ≈ I, eq. 14) and ρ_i from eq. (16); the residual
    z_k − (ρ − C b) is what the KF would see with a perfect attitude.  Small residuals
    (≈ the point noise / √n) mean the measurements and the evaluator's conventions agree,
    so larger KF errors belong to the filter.  None without measurements or map.
    """
    pts = run.fmap.get("points_feat0_m") or {}
    if (run.meas is None or not pts or len(run.meas["t"]) == 0
            or not np.all(np.isfinite(s.truth.q_tgt_from_eci))):
        return None
    pts = {int(k): np.asarray(v, float) for k, v in pts.items()}
    a = np.asarray(run.fmap["assumed_com_feat0_m"], float)
    R_cam_from_chs = np.asarray(run.scn.camera.R_cam_from_chs, float)
    p_cam_chs = np.asarray(run.scn.camera.left_position_chs_m, float)
    idx = _truth_index(run.truth["t"], s.t)
    q_chs = np.column_stack([run.truth[f"q_chs_from_eci_{c}"][idx] for c in "wxyz"])
    R_lvlh_from_tgt = (Rotation.from_quat(q_chs, scalar_first=True)
                       * Rotation.from_quat(s.truth.q_tgt_from_eci, scalar_first=True).inv()
                       ).as_matrix()
    frame_of_t = {round(float(t), 6): k for k, t in enumerate(s.t)}
    out = np.full((len(s.t), 3), np.nan)
    t_m = np.round(run.meas["t"], 6)
    alias = {int(j): int(i) for j, i in (run.fmap.get("aliases") or {}).items()}
    ids = np.array([alias.get(i, i) for i in run.meas["id"].astype(int)], dtype=int)
    p_cam = np.column_stack([run.meas[f"{c}_cam"] for c in AXES])
    rho_i = p_cam @ R_cam_from_chs + p_cam_chs                       # eq. (16), chs ≈ lvlh
    for t in np.unique(t_m):
        k = frame_of_t.get(float(t))
        rows = np.flatnonzero((t_m == t) & np.isin(ids, list(pts)))
        if k is None or len(rows) == 0:
            continue
        C = R_lvlh_from_tgt[k]
        r = np.array([pts[i] for i in ids[rows]]) - a
        z = np.mean(r @ C.T - rho_i[rows], axis=0)                   # eq. (17) left side
        out[k] = z - (s.truth.rho[k] - C @ s.truth.b_tgt)
    return out


def _map_rotation_err_deg(run: RunData, s: Series) -> float | None:
    """[deg] the angle between Σf,0 (:func:`frame_as_built`) and the frame the final map
    stands in (:func:`frame_from_tracks`): how far the map as a whole has turned by the end
    (a map drift no later measurement reveals, notes §22).  None outside rendered mode or
    when either is unavailable."""
    if not _has_tracks(run) or not np.all(np.isfinite(s.truth.R_feat0_from_body)):
        return None
    try:
        R_map, _ = frame_from_tracks(run, track_points(run))
    except ValueError:
        return None
    return float(np.degrees(Rotation.from_matrix(R_map @ s.truth.R_feat0_from_body.T)
                            .magnitude()))


MAP_TURN_MIN_POINTS = 5      # a frame's map frame turn needs this many true points in its fit
MAP_TURN_MIN_SPREAD = 0.2    # … spread across their longest axis by this share of along it
MAP_TURN_OUTLIER_M = 0.03    # a fit point this far off the turn fitted to all is not its track's
                             # point (a wrong re-identification): left out, once [m]
MAP_TURN_SMOOTH_S = 3.0      # the turn's slow part: its running median over this window [s]


def map_frame_turn(run: RunData, s: Series) -> np.ndarray | None:
    """(N, 3) [rad] per frame, the rotation vector of the map frame the back end's rigid fit
    measured in, against Σf,0: the weighted rotation, by scipy's ``align_vectors``, that
    takes the true Σf,0 coordinates of the fit's points (their tracks' body points,
    :func:`track_points`, through :func:`frame_as_built`) onto their map coordinates as the
    fit read them (map_fits.npz).  NaN on a frame without a fit, with fewer than
    ``MAP_TURN_MIN_POINTS`` points of the target in it or with points near a line
    (``MAP_TURN_MIN_SPREAD``: 512², seed 2014, 300 s: 42 of 2945 frames turned by 2–13°,
    most of them with 4–6 points spread 0.05–0.15 across; the filters, whose stated noise
    holds the geometry, did not follow them); None without the file (an attitude method
    but "rigid", a run written before it existed) or without Σf,0's truth.

    The rigid fit measures the attitude of this frame, so a filter that follows its
    measurements makes the same error: where the filter's error is this turn, it is the
    map's drift, which the fits cannot show the filters (only a loop closure pulls it
    back); what is left is the filter's own (notes §55–56)."""
    path = Path(run.run_dir) / MAP_FITS_FILE
    R_fb, o = s.truth.R_feat0_from_body, s.truth.p_origin_body
    if not _has_tracks(run) or not path.exists() or not np.all(np.isfinite(R_fb)):
        return None
    f = read_npz(path)
    lacks = [k for k in ("frame", "id", "X_feat0_m", "w") if k not in f]
    again = f"`satpose run --measurements {run.run_dir} --out DIR` writes it again"
    if lacks:
        msg = (f"{path}: no {lacks[0]!r} (edited, or not satpose's): the map frame's turn is "
               f"left out; {again}")
        if msg not in run.warnings:               # the figure asks again (plots.py)
            run.warnings.append(msg)
        return None
    n = {k: len(f[k]) if np.ndim(f[k]) else 0 for k in ("frame", "id", "X_feat0_m", "w")}
    frame = np.asarray(f["frame"])
    if len(set(n.values())) > 1 or np.shape(f["X_feat0_m"])[1:] != (3,) or np.ndim(f["frame"]) != 1:
        sizes = ", ".join(f"{k} {v}" for k, v in n.items())
        raise RunFileError(f"{path}: rows of unequal length ({sizes}; X_feat0_m "
                           f"{np.shape(f['X_feat0_m'])}), not as satpose writes it; {again}")
    bad = frame[(frame < 0) | (frame >= len(s.t))]
    if len(bad):
        raise RunFileError(f"{path}: frame {int(bad[0])} is outside the run's {len(s.t)} "
                           f"frames (another run's file?); {again}")
    tp = track_points(run)
    ok = tp.on_surface & np.all(np.isfinite(tp.mean_body), axis=1)
    index = {int(i): k for k, i in enumerate(tp.track_ids) if ok[k]}
    Y = (tp.mean_body - o) @ R_fb.T                         # true Σf,0 coordinates [m]
    out = np.full((len(s.t), 3), np.nan)
    frame = frame.astype(int)
    order = np.argsort(frame, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(frame[order]) != 0])
    for rows in np.split(order, starts[1:]) if len(order) else []:
        k = int(frame[rows[0]])
        rows = [r for r in rows if int(f["id"][r]) in index]
        for attempt in range(2):
            if len(rows) < MAP_TURN_MIN_POINTS:
                out[k] = np.nan
                break
            A = Y[[index[int(f["id"][r])] for r in rows]]
            B = np.asarray(f["X_feat0_m"][rows], float)
            w = np.asarray(f["w"][rows], float)
            ca, cb = w @ A / w.sum(), w @ B / w.sum()
            sv = np.linalg.svd(np.sqrt(w)[:, None] * (A - ca), compute_uv=False)
            if sv[1] < MAP_TURN_MIN_SPREAD * sv[0]:       # near a line: the turn about it is
                out[k] = np.nan                           # the coordinates' noise, magnified
                break
            R = Rotation.align_vectors(B - cb, A - ca, weights=w)[0]   # B − cb ≈ R (A − ca)
            out[k] = R.as_rotvec()
            off = np.linalg.norm(B - cb - R.apply(A - ca), axis=1) > MAP_TURN_OUTLIER_M
            if attempt == 1 or not off.any():
                break
            rows = [r for r, bad in zip(rows, off) if not bad]
    return out


def running_nanmedian(x: np.ndarray, t: np.ndarray, width_s: float) -> np.ndarray:
    """(N, k) the median of each column of x (N, k) over the samples within ±width_s/2 [s]
    of each time t (N,) that are finite, NaN where fewer than a third of the window's
    samples are."""
    out = np.full(x.shape, np.nan)
    half = 0.5 * width_s + 1e-9                 # both ends in, whatever the times' rounding
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right")
    good = np.all(np.isfinite(x), axis=1)
    for j, (a, b) in enumerate(zip(lo, hi)):
        seg = x[a:b][good[a:b]]
        if len(seg) and 3 * len(seg) >= b - a:
            out[j] = np.median(seg, axis=0)
    return out


def map_turn(run: RunData, s: Series) -> tuple[np.ndarray, np.ndarray] | None:
    """(per frame, its ``MAP_TURN_SMOOTH_S`` running median), both (N, 3) [rad], of
    :func:`map_frame_turn`, or None; computed once per run for the metrics and the figure
    (cached on ``run``)."""
    if run.map_turn is None:
        raw = map_frame_turn(run, s)
        run.map_turn = (() if raw is None else
                        (raw, running_nanmedian(raw, s.t, MAP_TURN_SMOOTH_S)))
    return run.map_turn or None


def _map_turn_metrics(run: RunData, s: Series) -> dict | None:
    """metrics.json frame.map_frame_turn: over the rotation window, the slow part of the map
    frame's turn (:func:`map_frame_turn`, its running median over ``MAP_TURN_SMOOTH_S``)
    max and RMS per axis [deg], each filter's attitude error RMS and the RMS of its error
    less that turn [deg], on the frames that have both; ``frame_rms_deg``: the per-frame
    turn's RMS.

    Why the slow part: a frame's turn is that of a handful of points' map coordinates,
    whose scatter turns it by tenths of a degree from frame to frame at 512²; the filters,
    whose stated noise holds that scatter, do not follow it.  512², seed 2014, 300 s, over
    50–300 s: the UKF's error less the per-frame turn had RMS 0.21 / 0.39 / 0.35° against
    the UKF's own 0.17 / 0.21 / 0.22°; less the turn's 3 s median, 0.11 / 0.17 / 0.17°
    against 0.18 / 0.22 / 0.23° (correlation 0.80 / 0.74 / 0.71; 1 s: 0.15 / 0.25 /
    0.23°; 10 s: 0.12 / 0.13 / 0.15°; notes §56)."""
    both = map_turn(run, s)
    if both is None:
        return None
    raw, turn = both
    lo, hi = run.scn.evaluation.rotation_window_s
    win = window_mask(lo, hi, s.t) & np.all(np.isfinite(turn), axis=1)
    rms = lambda x: np.degrees(np.sqrt(np.mean(x ** 2, axis=0))).tolist()
    each = window_mask(lo, hi, s.t) & np.all(np.isfinite(raw), axis=1)
    out = {"window_s": window_in_run(lo, hi, s.t), "n_frames": int(win.sum()),
           "smooth_s": MAP_TURN_SMOOTH_S,
           "max_deg": _nanmax_abs(np.degrees(turn[win])),
           "rms_deg": rms(turn[win]) if win.any() else None,
           "frame_rms_deg": rms(raw[each]) if each.any() else None}
    for f in FILTERS:
        e = s.rot[f]["att_err"]
        both = win & np.all(np.isfinite(e), axis=1)
        out[f"{f}_rms_deg"] = rms(e[both]) if both.any() else None
        out[f"{f}_beyond_turn_rms_deg"] = rms(e[both] - turn[both]) if both.any() else None
    return out


def compute_metrics(run: RunData, s: Series, assoc: dict | None = None) -> dict:
    """The metrics.json dict (DESIGN schema) of a loaded run and its error series.

    Non-finite values may remain; :func:`json_safe` turns them into None for the file.
    """
    m = {
        "mode": run.mode,
        "attitude_determination": {"triad": _std_deg(s.triad_err),
                                   "quest": _std_deg(s.quest_err),
                                   "rigid": _std_deg(s.rigid_err)},
        "translation": _translation_metrics(s, run.scn),
        "rotation": {f: _rotation_metrics(s, run.scn, f) for f in FILTERS},
        "timing": {k: (run.timing or {}).get(k) for k in
                   ("wall_s", "render_s", "front_end_s", "estimation_s")},
        "paper": PAPER,
        "frame": {"frame_ids": [int(i) for i in run.fmap["frame_ids"]],
                  # new track ids the back end took for a lost mapped point (re-identified)
                  "n_reidentified_ids": len(run.fmap.get("aliases") or {}),
                  # closures of the map onto its old part (FeatureFrameTracker.close_loop)
                  "n_loop_closures": len(run.fmap.get("loop_closures") or []),
                  # of them, adjustments of the whole map (estimation.map_adjust)
                  "n_map_adjustments": len(run.fmap.get("map_adjustments") or []),
                  "R_feat0_from_body": (s.truth.R_feat0_from_body.tolist() if np.all(
                      np.isfinite(s.truth.R_feat0_from_body)) else None),
                  # rendered: the final map's orientation as a whole against Σf,0
                  "map_rotation_err_deg": _map_rotation_err_deg(run, s),
                  # rendered, "rigid": the map frame each rigid fit measured in, per frame
                  "map_frame_turn": _map_turn_metrics(run, s)},
        # filters the back end stopped (covariance no longer PD): name -> {t, error}
        "filter_failures": dict(run.fmap.get("filter_failures") or {}),
    }
    ecl = eclipse_metrics(run, s)
    if ecl is not None:
        m["eclipse"] = ecl
    res = eq17_residual_at_truth(run, s)
    if res is not None and np.isfinite(res).any():
        ok = np.all(np.isfinite(res), axis=1)
        m["translation"]["eq17_residual_at_truth_rms_mm"] = (
            1e3 * np.sqrt(np.mean(res[ok] ** 2, axis=0))).tolist()
    if run.timing:
        m["timing"].update({k: v for k, v in run.timing.items() if k not in m["timing"]})
    pts = run.fmap.get("points_feat0_m") or {}
    body_pos = frame_body_positions(run, assoc)
    errs = [np.asarray(p, float) - s.truth.R_feat0_from_body @ (body_pos[int(i)]
                                                                  - s.truth.p_origin_body)
            for i, p in pts.items() if int(i) in body_pos]
    if errs and np.all(np.isfinite(errs)):
        d = np.linalg.norm(errs, axis=1)
        m["feature_map"] = {"n_points": len(errs), "point_err_max_mm": float(1e3 * d.max()),
                            "point_err_rms_mm": float(1e3 * np.sqrt(np.mean(d ** 2)))}
    if run.mode == "rendered" and run.labels is not None and run.meas is not None:
        m["front_end"] = front_end_metrics(run, assoc)
        fe_file = Path(run.run_dir) / "front_end.json"
        if fe_file.exists():             # the front end's own bookkeeping (pipeline/rendered.py)
            m["front_end"]["bookkeeping"] = read_json(fe_file)
        # `run --measurements`: the run whose front-end output this one estimated from
        src = getattr(getattr(run.scn, "meta", None), "measurements_from", "")
        if src:
            from pipeline.run import front_end_difference
            m["front_end"]["measurements_from"] = src
            # whether the front end that made them is this one (its record, copied here)
            m["front_end"]["measurements_front_end_differs"] = (
                front_end_difference(fe_file, run.scn, Path(src)) if fe_file.exists() else
                f"{fe_file} is missing: which front end made the measurements is not known")
    warnings = run.warnings + _window_warnings(run, s) + _never_started(run, s)
    if warnings:
        m["warnings"] = sorted(set(warnings))
    return m


def json_safe(x):
    """A copy of nested dicts/lists with non-finite floats replaced by None (valid JSON)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def evaluate_run(run_dir: str | Path) -> dict:
    """Evaluate a run directory against its truth and write ``metrics.json``; returns it."""
    run, s, assoc = run_series(run_dir)
    m = json_safe(compute_metrics(run, s, assoc))
    write_json(Path(run_dir) / "metrics.json", m)
    return m
