"""Run the back end over a sequence of frames and write its outputs into a run directory.

Files (all atomic, via pipeline.io):
  estimates.csv     one row per frame, columns :data:`ESTIMATE_COLUMNS`
  covariances.npz   t (N,), P_kf (N, 9, 9), P_ekf (N, 11, 11), P_ukf (N, 11, 11) — error-state
                    covariances, NaN where a filter is not running yet; P_kf/P_ekf/P_ukf
                    (and the *_sig_* columns) are the filter's P plus the frame chain's
                    consider covariance (back_end.kf_chain_consider_covariance,
                    chain_consider_covariance): the error of a re-established frame that no
                    measurement reveals — in "rigid" mode (rendered), the map frame's drift
                    instead (FeatureFrameTracker.map_drift_cov; for the KF its share in b,
                    back_end.kf_map_drift_consider_covariance)
  feature_map.json  frame ids, assumed CoM, averaged feature coordinates in feat0, reframes
  map_fits.npz      "rigid" attitude only (rendered mode's default; a synthetic run with
                    it writes the file too, which the evaluation does not read): every
                    frame's rigid fit, one row per point: frame (R,) index, id (R,) the
                    measurement's track id, X_feat0_m (R, 3) [m] its map coordinates as the
                    fit read them, w (R,) the fit's weight — for the evaluation's map frame
                    turn (notes §56)

NEES (computed by the evaluator against truth; the truth never enters here in rendered mode):
  KF  : e = [ρ_true − ρ̂, ρ̇_true − ρ̂̇, b_true − b̂] in target LVLH / tgt axes, NEES = eᵀ P_kf⁻¹ e
        (9 dof), b_true = target.com_offset_b_mm / 1000 in tgt axes.
  EKF/UKF : e = [attitude_error(q̂_tgt_from_eci, q_tgt_from_eci) (rad, tgt axes),
        ω_true − ω̂ (rad/s, tgt), I_true − Î (feat0 axes)], NEES = eᵀ P⁻¹ e (11 dof).
        Truth in tgt axes: q_tgt_from_eci = q(R_feat0_from_body R_body_from_eci),
        ω_tgt = R_feat0_from_body ω_body, J_f = R_feat0_from_body J R_feat0_from_bodyᵀ / J_f[0,0].
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from estimators.attitude import triad
from estimators.back_end import (BackEnd, BackEndConfig, InitialState, KFTuning,
                                 RotationTuning, StepEstimate)
from estimators.feature_frame import largest_triangle
from estimators.rotational import is_rigid_body_inertia, ratios_from_inertia
from estimators.rotations import dcm_from_quat, quat_from_dcm, quat_from_rotvec, quat_mul
from estimators.stereo_frame import ChaserPose, StereoFrame
from pipeline.io import atomic_path, write_csv, write_json
from pipeline.rig import StereoRig
from pipeline.truth import Truth
from scenes.config import Scenario, ScenarioError

_AX = "xyz"
_RATIOS = ("Iyy", "Izz", "Ixy", "Ixz", "Iyz")
ESTIMATE_COLUMNS = (
    ["t", "n_features", "frame_k"]
    + [f"triad_q_{a}" for a in "wxyz"] + [f"quest_q_{a}" for a in "wxyz"]
    + [f"rigid_q_{a}" for a in "wxyz"]
    + [f"kf_rho_{a}" for a in _AX] + [f"kf_rhodot_{a}" for a in _AX] + [f"kf_b_{a}" for a in _AX]
    + [f"kf_sig_rho_{a}" for a in _AX] + [f"kf_sig_rhodot_{a}" for a in _AX]
    + [f"kf_sig_b_{a}" for a in _AX] + ["kf_nis"]
    + [c for f in ("ekf", "ukf") for c in
       [f"{f}_q_{a}" for a in "wxyz"] + [f"{f}_omega_{a}" for a in _AX]
       + [f"{f}_{r}" for r in _RATIOS] + [f"{f}_sig_att_{a}" for a in _AX]
       + [f"{f}_sig_omega_{a}" for a in _AX] + [f"{f}_sig_{r}" for r in _RATIOS]
       + [f"{f}_nis"]])


def mean_motion(scn: Scenario) -> float:
    """Target orbit mean motion n = √(μ/a³) [rad/s]."""
    a = scn.orbit.target.a_km * 1e3
    return float(np.sqrt(scn.environment.mu_m3_s2 / a**3))


def true_feature_frame(scn: Scenario, ids: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Truth (evaluation/synthetic set-up only): R_feat0_from_body (3, 3) and the true CoM
    (body origin) in feat0 coordinates (3,) [m] for the frame built on ``ids``."""
    pos = scn.target.feature_positions()
    po, px, pp = (pos[i] for i in ids)
    R_body_from_feat0 = triad(po, px, pp)
    return R_body_from_feat0.T, R_body_from_feat0.T @ (-po)


def synthetic_initial_state(scn: Scenario, truth: Truth, R_feat0_from_body: np.ndarray,
                            k0: int = 0) -> InitialState:
    """Truth at frame k0 plus the paper's stated initial errors (section 6)."""
    kf, rot = scn.estimation.kf, scn.estimation.rotation
    q_true = quat_from_dcm(R_feat0_from_body @ dcm_from_quat(truth.q_body_from_eci[k0]))
    q0 = quat_mul(quat_from_rotvec(np.deg2rad(rot.attitude_err0_deg)), q_true)
    return InitialState(
        rho_lvlh=truth.rho_lvlh[k0] + np.asarray(kf.position_err0_mm) * 1e-3,
        rhodot_lvlh=truth.rhodot_lvlh[k0] + np.asarray(kf.velocity_err0_mm_s) * 1e-3,
        b_tgt=np.asarray(kf.b0_mm) * 1e-3,
        q_tgt_from_eci=q0,
        omega_tgt=R_feat0_from_body @ truth.omega_body[k0] + np.deg2rad(rot.omega_err0_deg_s),
        inertia_ratios=np.asarray(rot.inertia_ratios0, float))


# Stream id of the Monte Carlo initial-error draw: the draw uses its own generator,
# default_rng([run.seed, DRAW_STREAM]), so the measurement noise of a seed (default_rng(seed))
# is the same with fixed and with drawn initial estimates.
DRAW_STREAM = 0x5EED_0E0
MAX_INERTIA_DRAWS = 1000      # draws of the inertia-ratio error before the prior is refused


def drawn_initial_state(scn: Scenario, truth: Truth, R_feat0_from_body: np.ndarray,
                        k0: int, rng: np.random.Generator) -> InitialState:
    """Monte Carlo harness only (``montecarlo.initial_estimate = "drawn"``, synthetic mode):
    the truth at frame k0 plus an initial estimation error drawn from each filter's own P0,
    x̂0 = x0_true + e, e ~ N(0, P0) (Bar-Shalom §5.4.2: a NEES test needs the initial error
    distributed as the filter's initial covariance says) — except the inertia ratios' e_I,
    drawn from N(0, P_II) conditioned on a rigid body (see below).

    This is the evaluation harness constructing a statistically valid test, not an
    estimator reading the truth: a normal run uses :func:`synthetic_initial_state` (the
    paper's fixed errors), rendered mode neither.

    KF, P1,0 = P0_diag I9 (section 6): ρ̂0 = ρ + e_ρ [m, target LVLH], ρ̂̇0 = ρ̇ + e_ρ̇ [m/s],
    b̂0 = b + e_b [m, tgt axes], b = target.com_offset_b_mm (the truth the evaluator uses).
    EKF/UKF, P2,0 on the δθ error state (RotationTuning.matrices: attitude block ×4 of the
    paper's δq13 value): q̂ ⊗ exp(δθ) = q in q_eci_from_tgt (estimators/rotational.py), i.e.
    q̂_tgt_from_eci = exp(e_θ) ⊗ q_tgt_from_eci with e_θ [rad, tgt axes] (sign immaterial for
    the symmetric draw); ω̂0 = ω_tgt + e_ω [rad/s]; ratios0 = the true ratios in Σf,0 axes
    (R J Rᵀ, eq. 31) + e_I.  Units: SI, errors in the filters' own error-state conventions.
    """
    kf, r = scn.estimation.kf, scn.estimation.rotation
    P0_kf = kf.P0_diag * np.eye(9)
    P0_rot = RotationTuning(P0_attitude_omega_diag=r.P0_attitude_omega_diag,
                            P0_inertia_diag=r.P0_inertia_diag).matrices()[0]
    e_kf = rng.multivariate_normal(np.zeros(9), P0_kf)
    e_rot = rng.multivariate_normal(np.zeros(11), P0_rot)
    q_true = quat_from_dcm(R_feat0_from_body @ dcm_from_quat(truth.q_body_from_eci[k0]))
    J = R_feat0_from_body @ scn.target.inertia @ R_feat0_from_body.T
    ratios_true = ratios_from_inertia(J)
    # the ratios' error is drawn again until the start is a rigid body (P0's σ 0.2 leaves
    # most draws non-physical, e.g. 14 of 20 seeds: no body tumbles like that): e_I from
    # N(0, P_II) conditioned on that — P2,0 is block diagonal, so δθ, δω are untouched
    C_II = P0_rot[6:11, 6:11]
    for _ in range(MAX_INERTIA_DRAWS):
        if is_rigid_body_inertia(ratios_true + e_rot[6:11]):
            break
        e_rot[6:11] = rng.multivariate_normal(np.zeros(5), C_II)
    else:
        raise ValueError(f"estimation.rotation.P0_inertia_diag: no rigid-body start in "
                         f"{MAX_INERTIA_DRAWS} draws; the prior is far wider than any body")
    return InitialState(
        rho_lvlh=truth.rho_lvlh[k0] + e_kf[0:3],
        rhodot_lvlh=truth.rhodot_lvlh[k0] + e_kf[3:6],
        b_tgt=np.asarray(scn.target.com_offset_b_mm) * 1e-3 + e_kf[6:9],
        q_tgt_from_eci=quat_mul(quat_from_rotvec(e_rot[0:3]), q_true),
        omega_tgt=R_feat0_from_body @ truth.omega_body[k0] + e_rot[3:6],
        inertia_ratios=ratios_true + e_rot[6:11])


def refuse_drawn_outside_synthetic(scn: Scenario, mode: str) -> None:
    """ScenarioError unless the Monte Carlo "drawn" start is asked for in synthetic mode
    only: it draws the initial error around the truth, which rendered mode never sees."""
    if mode != "synthetic" and scn.montecarlo.initial_estimate == "drawn":
        raise ScenarioError("montecarlo.initial_estimate = 'drawn' draws the initial error "
                            "around the truth: synthetic mode only")


def attitude_and_noise(scn: Scenario, mode: str) -> tuple[str, str]:
    """(attitude method, measurement-noise mode) the back end uses in this mode: rendered
    mode has its own keys (``estimation.*_rendered``)."""
    est = scn.estimation
    if mode == "rendered":
        return est.attitude_method_rendered, est.measurement_noise_rendered
    return est.attitude_method, est.measurement_noise


def build_back_end(scn: Scenario, truth: Truth | None, frames: list[StereoFrame],
                   mode: str) -> BackEnd:
    """BackEnd from a scenario.  Synthetic mode uses truth for the initial state and the
    assumed CoM exactly as the paper defines them; rendered mode passes None for both."""
    if mode not in ("synthetic", "rendered"):
        raise ValueError(f"mode must be 'synthetic' or 'rendered', got {mode!r}")
    est = scn.estimation
    rig = StereoRig.from_config(scn.camera).geometry()
    r = est.rotation
    rot = RotationTuning(P0_attitude_omega_diag=r.P0_attitude_omega_diag,
                         P0_inertia_diag=r.P0_inertia_diag, Q_diag=r.Q_diag, R_diag=r.R_diag,
                         Q_attitude_omega_propagated_diag=r.Q_attitude_omega_propagated_diag,
                         inertia_ratios0=tuple(r.inertia_ratios0), ukf_kappa=r.ukf_kappa,
                         ukf_alpha=r.ukf_alpha, ukf_beta=r.ukf_beta,
                         propagated_q_model=r.propagated_q_model,
                         inertia_q_gain=r.inertia_q_gain)
    method, noise = attitude_and_noise(scn, mode)
    Q_kf = est.kf.Q_diag
    if mode == "synthetic" and noise == "propagated" and est.kf.Q_diag_propagated is not None:
        Q_kf = est.kf.Q_diag_propagated
    rendered = mode == "rendered"
    kf = KFTuning(P0_diag=est.kf.P0_diag, Q_diag=Q_kf, R_diag_m2=est.kf.R_diag_m2,
                  Q_translation_diag=est.kf.Q_translation_rendered if rendered else None,
                  z_bias_sigma_m=1e-3 * est.kf.z_bias_rendered_mm if rendered else 0.0,
                  z_bias_tau_s=est.kf.z_bias_tau_rendered_s)
    init_ids = reframe_ids = assumed = s0 = None
    # rendered mode: b prior from the extent of the mapped points (BackEnd module doc);
    # synthetic mode keeps the paper's P1,0.
    com_prior = "paper" if mode == "synthetic" else est.kf.com_prior_rendered
    depth = est.kf.com_depth_over_width
    # rendered mode: rotational filters start from a line fit to the first attitudes
    n_omega = est.rotation.omega_init_frames
    if mode == "synthetic":
        if truth is None:
            raise ValueError("synthetic mode needs the truth for its initial state")
        init_ids = est.initial_frame_ids
        k0 = first_defining_frame(scn, frames, truth)
        if init_ids is None:          # same choice the tracker would make on the first frame
            init_ids = largest_triangle(frames[k0].ids, frames[k0].p_cam)
        reframe_ids = est.reframe_ids
        R_f0_b, com_feat0 = true_feature_frame(scn, tuple(init_ids))
        assumed = com_feat0 + np.asarray(scn.target.com_offset_b_mm) * 1e-3   # o_r = o_t + b
        if scn.montecarlo.initial_estimate == "drawn":          # harness only (see there)
            rng = np.random.default_rng([scn.run.seed, DRAW_STREAM])
            s0 = drawn_initial_state(scn, truth, R_f0_b, k0, rng)
        else:
            s0 = synthetic_initial_state(scn, truth, R_f0_b, k0)
    else:
        refuse_drawn_outside_synthetic(scn, mode)
    h_att = est.kf.h_attitude_rendered if mode == "rendered" else est.kf.h_attitude
    cfg = BackEndConfig(n_rad_s=mean_motion(scn), dt_s=scn.run.dt_s, rig=rig,
                        attitude_method=method, noise_mode=noise, kf_h_attitude=h_att,
                        kf=kf, rotation=rot, initial_frame_ids=init_ids,
                        reframe_ids=reframe_ids, assumed_com_feat0_m=assumed, initial_state=s0,
                        com_prior=com_prior, com_depth_over_width=depth,
                        omega_init_frames=n_omega,
                        reidentify=method == "rigid" and est.reidentify_mapped,
                        remap_after_reframe=est.remap_after_reframe,
                        loop_closure=method == "rigid" and est.loop_closure,
                        map_adjust=method == "rigid" and est.map_adjust,
                        kf_refilter=method == "rigid" and est.kf_refilter,
                        rot_refilter=method == "rigid" and est.rotation_refilter,
                        rot_refilter_growth=est.rotation_refilter_growth,
                        rot_refilter_min_move_deg=est.rotation_refilter_min_move_deg,
                        map_drift_consider=method == "rigid" and est.map_drift_consider,
                        closure_seed=est.loop_closure_seed,
                        map_drift_noise=method == "rigid" and est.map_drift_noise)
    return BackEnd(cfg)


def _nan(n: int) -> list[float]:
    return [np.nan] * n


def rot_covariance(e: StepEstimate, name: str) -> np.ndarray:
    """(11, 11) reported covariance of filter ``name``: its P + the chain's consider term
    (NaN before the filter runs)."""
    s, Pc = (e.ekf, e.ekf_P_consider) if name == "ekf" else (e.ukf, e.ukf_P_consider)
    if s is None:
        return np.full((11, 11), np.nan)
    return s.P if Pc is None else s.P + Pc


def kf_covariance(e: StepEstimate) -> np.ndarray:
    """(9, 9) reported KF covariance: its P + the chain's consider term (NaN before the KF
    runs)."""
    if e.kf is None:
        return np.full((9, 9), np.nan)
    return e.kf.P if e.kf_P_consider is None else e.kf.P + e.kf_P_consider


def estimate_row(e: StepEstimate) -> list[float]:
    """One estimates.csv row (order of ESTIMATE_COLUMNS)."""
    row = [e.t, e.n_features, e.frame_k]
    row += list(e.q_triad) if e.q_triad is not None else _nan(4)
    row += list(e.q_quest) if e.q_quest is not None else _nan(4)
    row += list(e.q_rigid) if e.q_rigid is not None else _nan(4)
    if e.kf is not None:
        row += list(e.kf.x) + list(np.sqrt(np.diag(kf_covariance(e)))) + [e.kf_nis]
    else:
        row += _nan(19)
    for s, nis, P in ((e.ekf, e.ekf_nis, rot_covariance(e, "ekf")),
                      (e.ukf, e.ukf_nis, rot_covariance(e, "ukf"))):
        if s is not None:
            sig = np.sqrt(np.diag(P))
            row += (list(s.q_tgt_from_eci) + list(s.omega_tgt) + list(s.ratios)
                    + list(sig) + [nis])
        else:
            row += _nan(4 + 3 + 5 + 11 + 1)
    return row


def first_defining_frame(scn: Scenario, frames: list[StereoFrame], truth: Truth) -> int:
    """Synthetic mode: the first frame that can define Σf,0 (paper 3.1) — one that sees
    ``estimation.initial_frame_ids``, or any three features when the key is unset.
    ScenarioError when none does (the cameras never see the target: a chaser ahead of the
    target or on it, a camera turned away), naming the geometry at t = 0 and the keys."""
    ids = scn.estimation.initial_frame_ids
    for k, f in enumerate(frames):
        if (len(f.ids) >= 3 if ids is None else all(i in f.ids for i in ids)):
            return k
    p = np.asarray(truth.p_com_cam[0], float)
    r = float(np.linalg.norm(p))
    off = float(np.degrees(np.arccos(np.clip(p[2] / r, -1.0, 1.0)))) if r > 0 else 0.0
    what = ("features " + ", ".join(map(str, ids)) + " (estimation.initial_frame_ids)"
            if ids is not None else "three of target.features")
    raise ScenarioError(
        f"no frame of the run sees {what} at once: at t = 0 the target's centre is "
        f"{r:.3g} m from the left camera, {off:.0f}° off its optical axis (the paper "
        f"scenario's: 9.4 m, 2°); check orbit.chaser against orbit.target "
        f"(mean_anomaly_deg < 0 puts the chaser behind the target), camera.R_cam_from_chs "
        f"and the camera's field of view")


MAP_FITS_FILE = "map_fits.npz"


def write_map_fits(run_dir: Path, fits: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]
                   ) -> None:
    """run_dir/map_fits.npz (module doc) of the rigid fits (frame, ids, X, w); without any
    (another attitude method) an earlier run's file is removed, so none is left beside
    estimates it does not belong to."""
    path = run_dir / MAP_FITS_FILE
    if not fits:
        path.unlink(missing_ok=True)
        return
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, frame=np.concatenate([np.full(len(i), k) for k, i, _, _ in fits]),
                     id=np.concatenate([i for _, i, _, _ in fits]),
                     X_feat0_m=np.concatenate([X for _, _, X, _ in fits]),
                     w=np.concatenate([w for _, _, _, w in fits]))


def run_estimation(scn: Scenario, truth: Truth | None, frames: list[StereoFrame],
                   chaser_poses: list[ChaserPose], run_dir: str | Path, mode: str) -> dict:
    """Run the back end over the frames and write estimates.csv, covariances.npz and
    feature_map.json into run_dir.  Returns {"estimation_s", "n_frames", "per_frame_ms"}."""
    if len(frames) != len(chaser_poses):
        raise ValueError(f"{len(frames)} frames but {len(chaser_poses)} chaser poses")
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    be = build_back_end(scn, truth if mode == "synthetic" else None, frames, mode)
    rows, P_kf, P_ekf, P_ukf = [], [], [], []
    fits = []                                   # (frame, ids, X, w) of each rigid fit
    for k, (f, c) in enumerate(zip(frames, chaser_poses)):
        e = be.step(f, c)
        if e.fit_ids is not None:
            fits.append((k, e.fit_ids, e.fit_X_feat0_m, e.fit_w))
        rows.append(estimate_row(e))
        P_kf.append(kf_covariance(e))
        P_ekf.append(rot_covariance(e, "ekf"))
        P_ukf.append(rot_covariance(e, "ukf"))
    elapsed = time.perf_counter() - t0
    write_csv(run_dir / "estimates.csv", ESTIMATE_COLUMNS, np.array(rows))
    with atomic_path(run_dir / "covariances.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, t=np.array([f.t for f in frames]), P_kf=np.array(P_kf),
                     P_ekf=np.array(P_ekf), P_ukf=np.array(P_ukf))
    write_map_fits(run_dir, fits)
    write_json(run_dir / "feature_map.json", be.feature_map())     # last: a run's "done"
    return {"estimation_s": elapsed, "n_frames": len(frames),
            "per_frame_ms": 1e3 * elapsed / max(1, len(frames))}
