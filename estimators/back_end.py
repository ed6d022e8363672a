"""The back end: one StereoFrame + ChaserPose in, that step's estimates out.

Per step: feature-frame bookkeeping and TRIAD/QUEST (section 3) -> translational KF on
eq. (17) (section 4) -> rotational EKF and UKF on eq. (26)/(41) (section 5), both fed the
same measured attitude (TRIAD, QUEST or the rigid fit of all mapped points,
``attitude_method``; feature_frame module doc).

Measurement noise, ``noise_mode``:
  "paper"      — the fixed R1 (KF) and R2 (rotation) of section 6.
  "propagated" — per frame, first order, from the point covariances cov_cam:
      attitude: δθ = G δp with G = ∂δθ/∂p of the chosen attitude method (finite
      differences through TRIAD/QUEST and the frame chain), R_rot = G Σ_p Gᵀ [rad²];
      KF (eq. 17): z = (1/n) Σ_i (C r_i − ρ_i).  A point error δp_j enters twice: directly
      through ρ_j (−(1/n) C_o^c δp_j) and through the attitude, C(I + [δθ×]) r_i, whose
      mean over the points is the lever arm of the attitude error about the assumed mass
      centre: −C [r̄×] G δp with r̄ = (1/n) Σ r_i.  The residual z − H x, H = [I, 0, −C],
      holds C (r̄ + b) (the points about the *true* mass centre), so the attitude error's
      lever arm is r̄ + b, taken at the prior b0 (not the running b̂: that feeds back and
      b̂ diverged); with r̄ alone and |b| = 0.37 m the paper scenario's KF NIS was 8.
      b's prior spread P_bb = P1,0[b] adds C E[[δb×] R_rot [δb×]ᵀ] Cᵀ (independent of δθ).
      So J = −(1/n) C_o^c S − C [(r̄ + b0)×] G and
      R_z = J Σ_p Jᵀ + C (Σ_i Cov(X̂_i)) Cᵀ / n², the last term the scatter of the averaged
      coordinates (eq. 5) treated as white — it is in fact a slowly varying bias.
      The frozen error of a re-established frame (eq. 10) is not in R: it is reported as a
      consider covariance, for the EKF/UKF (:func:`chain_consider_covariance`: its rotation
      δ) and for the KF, whose b absorbs δ and the frozen origin's error η_o (the map
      restarts in the chain's frame, ``remap_after_reframe``, so z − H x = C [η_o +
      δ × (X_o − o_r + b)]; the sensitivity S = ∂x̂/∂(δ, η_o) is carried through every
      predict and update, :func:`kf_chain_residual_jacobian`,
      :func:`kf_chain_sensitivity_update`, :func:`kf_chain_consider_covariance`).
      Not modelled: CoM-model errors.

KF gain, ``kf_h_attitude`` (propagated mode; paper mode keeps eq. 17 as written):
  "measured"  — H = [I, 0, −Ĉ] with this frame's measured attitude Ĉ = C (I + [θ×]) in the
      innovation and in the gain.  The innovation's noise v = C [θ×](r̄ + b) and the gain
      K(Ĉ) then share θ: E[K v] ≠ 0 (per update second order in θ, b row ≈
      P_bb E[[θ×] Cᵀ S⁻¹ C [θ×]] (r̄ + b)) — an errors-in-variables bias that the KF pulls
      back only as fast as b is observable, i.e. slowly along the mean spin axis (notes §2).
      Paper scenario, propagated noise: b ends ≈ −4 / −4 / +5 mm (≈ 8 mm along the spin
      axis, 20-seed mean) at σ_b ≈ 0.8 mm; gone with noise-free points and gone with the
      true C in H (docs/estimation-notes.md §8).
  "predicted" — the innovation keeps H = [I, 0, −Ĉ] (so its noise stays the white
      C [θ×](r̄ + b) + point terms of R_kf above), but the gain and the covariance update use
      H_p = [I, 0, −Ĉ_p], Ĉ_p = R_lvlh_from_cam R_cam_from_eci R̂_eci_from_tgt of the
      rotational reference filter's *prediction* at t (UKF, or the EKF if it failed; before
      this frame's update), which does not depend on this frame's θ: E[K_p v] = 0, and
      K_p (Ĥ − H_p) e is second order.  (H_p in the innovation as well removed the bias too,
      but its noise C [φ×] b follows the slowly varying prediction error φ.)  Before the
      rotational filters run (the first frame; rendered start-up) the gain falls back to the
      measured attitude.

KF measurement bias (rendered mode, ``KFTuning.z_bias_sigma_m``): z carries a slowly varying
error of a few millimetres (the map's generations disagree as the view changes) that R_kf
takes for white; the KF carries it as a Gauss–Markov bias β (estimators/translational.py),
so ρ̇ is not bent to follow it.  A bridge predicts z as H x̂ + β̂; a loop closure turns the
cross-covariance P_xβ with x.  x̂, P stay the nine states (estimates.csv, covariances.npz);
the frame chain's sensitivity S (TRIAD/QUEST re-framing) is carried for x alone.

The paper's rotational matrices are on the quaternion vector part δq13 ≈ δθ/2; the filters
run on δθ, so their attitude blocks of P0, Q and R are multiplied by 4 (equivalent).

Mass-centre prior, ``com_prior`` (rendered mode; the paper's P1,0 needs a known CoM):
  "paper"   — b0 = initial_state.b_tgt (or 0), P_bb = P1,0[b] = P0_diag I3.
  "extent"  — the assumed CoM o_r is the centroid c of the points mapped when Σf,0 is built,
      i.e. of the visible surface only; the true CoM lies inside the body, *behind* that
      surface as seen from the camera.  Model (feat0 = tgt axes): v = unit(c − o_cam) the
      viewing direction through the centroid, camera o_cam = −R_cam_from_feat0ᵀ origin_cam;
      w = the largest extent of the mapped points across v (max − min along the principal
      in-plane axis); the body is taken ``com_depth_over_width`` × w deep, so the CoM sits
      at depth h = w·com_depth_over_width/2 behind c, uncertain by σ_v = h (anywhere from
      the surface to the full depth at 1σ);  across v the CoM is uncertain by the per-axis
      RMS spread of the points about c, σ⊥ (floored at √P0_diag).  With b = o_r − o_t:
      b0 = −h v,  P_bb = σ_v² v vᵀ + σ⊥² (I − v vᵀ).
      The KF starts at ρ0 = z + C b0 (eq. 17, H = [I, 0, −C]), so ρ0's error is C (b0 − b):
      P0 = P1,0 with its b block removed, + J P_bb Jᵀ, J = [C; 0; I] (b block P_bb, ρ block
      P1,0[ρ] + C P_bb Cᵀ for the eq. 17 noise, ρ–b cross-covariance C P_bb).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from estimators.covariance import CovarianceError
from estimators.feature_frame import (AttitudeMeasurement, FeatureFrameTracker, LoopClosure,
                                      rigid_fits)
from estimators.rotational import (NE, RotState, RotationalEKF, RotationalUKF,
                                   inertia_matrix, inertia_process_noise, qconj, qexp, qlog,
                                   qmul, ratios_from_inertia)
from estimators.rotational import quat_from_matrix as quat_from_dcm
from estimators.rotations import dcm_from_quat, skew
from estimators.stereo_frame import ChaserPose, RigGeometry, StereoFrame
from estimators.translational import KFState, TranslationalKF, measurement_matrix


# the rotational re-filter's innovation gate, χ²(3) 99.9 %: a record whose attitude re-fitted
# to the adjusted map the filter cannot hold is left out (``BackEnd._refilter_rot``)
REFILTER_NIS_GATE = 16.27


@dataclass(frozen=True)
class KFTuning:
    """Section 6: P1,0 = P0_diag I9, Q1 = Q_diag I9 (ηηᵀ of eq. 21), R1 = R_diag_m2 I3 [m²].

    Q_translation_diag: Q1's ρ, ρ̇ entries in its place (b keeps Q_diag); None: Q_diag.
    z_bias_sigma_m [m], z_bias_tau_s [s]: the Gauss–Markov bias of z the KF carries
    (estimators/translational.py; σ = 0: none)."""

    P0_diag: float = 1e-2
    Q_diag: float = 1e-8
    R_diag_m2: float = 4e-4
    Q_translation_diag: float | None = None
    z_bias_sigma_m: float = 0.0
    z_bias_tau_s: float = 20.0

    def Q1(self) -> np.ndarray:
        """(9, 9) Q1 = ηηᵀ of eq. (21) on [ρ, ρ̇, b]."""
        q_t = self.Q_diag if self.Q_translation_diag is None else self.Q_translation_diag
        return np.diag(np.r_[[q_t] * 6, [self.Q_diag] * 3])


@dataclass(frozen=True)
class RotationTuning:
    """Section 6 values (attitude entries on δq13, as the paper states them).

    P0 = diag(P0_attitude_omega_diag I6, P0_inertia_diag I5), Q2 = Q_diag I11 per step,
    R2 = R_diag I3; UKF κ, α, β (eqs. 47, 49); RK4 substeps per frame interval.
    """

    P0_attitude_omega_diag: float = 8e-5
    P0_inertia_diag: float = 4e-2
    Q_diag: float = 1e-12
    R_diag: float = 2e-5
    inertia_ratios0: tuple[float, float, float, float, float] = (1.0, 1.0, 0.0, 0.0, 0.0)
    ukf_kappa: float = 0.0
    ukf_alpha: float = 0.005
    ukf_beta: float = 3.0
    substeps: int = 1          # RK4 steps per frame: 1.5e-8 deg from 2 steps over 300 s
    # "propagated" noise mode only (not in paper): process noise on the attitude and rate
    # errors per step (δq13 units for attitude, like Q_diag), standing for the model error
    # of the inertia ratios while they converge (docs/estimation-notes.md); inertia block
    # keeps Q_diag.
    Q_attitude_omega_propagated_diag: float = 1e-9
    # "propagated" mode: "constant" = the value above on q and ω every step; "inertia" = that
    # value as a floor plus inertia_q_gain × the first-order effect of the inertia
    # uncertainty P_II over one step (rotational.inertia_process_noise, estimation notes)
    propagated_q_model: Literal["constant", "inertia"] = "inertia"
    inertia_q_gain: float = 1.0

    def matrices(self, noise_mode: str = "paper") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """P0 (11, 11), Q (11, 11), R (3, 3) on the δθ error state."""
        att = np.array([4.0] * 3 + [1.0] * 8)           # δθ = 2 δq13
        P0 = np.diag(np.r_[[self.P0_attitude_omega_diag] * 6, [self.P0_inertia_diag] * 5]
                     * att)
        q_aw = self.Q_attitude_omega_propagated_diag if noise_mode == "propagated" \
            else self.Q_diag
        Q = np.diag(np.r_[[q_aw] * 6, [self.Q_diag] * 5] * att)
        return P0, Q, 4.0 * self.R_diag * np.eye(3)


@dataclass(frozen=True)
class InitialState:
    """Explicit initial estimate (synthetic/paper mode), at the first frame's time.

    rho_lvlh (3,) [m], rhodot_lvlh (3,) [m/s], b_tgt (3,) [m]; q_tgt_from_eci (4,);
    omega_tgt (3,) [rad/s]; inertia_ratios (5,) or None for the tuning's initial ratios
    """

    rho_lvlh: np.ndarray
    rhodot_lvlh: np.ndarray
    b_tgt: np.ndarray
    q_tgt_from_eci: np.ndarray
    omega_tgt: np.ndarray
    inertia_ratios: np.ndarray | None = None


@dataclass(frozen=True)
class BackEndConfig:
    """Everything the back end knows.  No scenario types: plain values only.

    n_rad_s : target orbit mean motion [rad/s]; dt_s : nominal frame interval [s]
    assumed_com_feat0_m : (3,) assumed mass centre in feat0 coordinates [m], or None for
        the centroid of the points mapped when Σf,0 is built (rendered mode)
    initial_state : explicit, or None = from the first measurements (rendered mode):
        ρ from eq. (17) with b = b0 (0 for "paper"), ρ̇ = 0; q and ω from a least-squares
        line through the first ``omega_init_frames`` attitudes, its covariance added to P0
        (``BackEnd._attitude_fit``).
    com_prior : "paper" (b0 = initial_state.b_tgt or 0, P1,0[b]) or "extent" (module doc:
        the CoM behind the visible surface, from the mapped points; rendered mode)
    com_depth_over_width : "extent" only: assumed body depth / visible width [-]
    kf_h_attitude : "measured" or "predicted": the attitude of the KF's gain (module doc;
        propagated noise mode only, paper mode always uses the measured one)
    reidentify : attitude method "rigid" only: a new feature id that lands on one lost
        mapped point takes that point's id (``FeatureFrameTracker.canonical``)
    remap_after_reframe : methods "triad"/"quest": a reframe restarts the averaged
        coordinates in the new chain's frame (``FeatureFrameTracker._restart_map``); the
        KF's chain sensitivity follows (:func:`kf_chain_residual_jacobian`)
    loop_closure : attitude method "rigid" only: register the points in view to the old
        part of the map and move the recent part onto it (``FeatureFrameTracker.close_loop``);
        the filters' states follow (``BackEnd._follow_closure``)
    map_adjust : with ``loop_closure``: a registration records its pairs of old and young
        ids as twins and the whole map, keyframe poses and points, is adjusted
        (``FeatureFrameTracker._twin``, ``_adjust``, :mod:`estimators.map_adjust`) instead
        of moving the recent part a share of the way
    kf_refilter : with ``map_adjust``: when the map is adjusted, the KF is run again over
        every update it has made, eq. (17) formed anew from the adjusted coordinates
        (``BackEnd._refilter_kf``), instead of following the map's rigid move
    rot_refilter : with ``map_adjust``: when the map is adjusted and the record has grown by
        ``rot_refilter_growth`` since the last time, or the adjustment moved the points in
        view by ``rot_refilter_min_move_deg`` or more, the EKF and UKF are run again from
        their start over every attitude update they have made, each attitude re-fitted to
        the adjusted coordinates (``BackEnd._refilter_rot``)
    rot_refilter_growth : the record's relative growth between two rotational re-filters
        (0: at every adjustment); the cost of one grows with the run's length
    rot_refilter_min_move_deg : [deg] an adjustment that moves the points in view this much
        re-filters whatever the growth (inf: never)
    map_drift_consider : attitude method "rigid" only: report the EKF/UKF covariance with
        the map frame's drift against Σf,0 as a consider term
        (``FeatureFrameTracker.map_drift_cov``, :func:`chain_consider_covariance`), and the
        KF's b block with what that drift does to the mass centre's map coordinates
        (:func:`kf_map_drift_consider_covariance`)
    closure_seed : seed of the loop closure's RANSAC draws (``FeatureFrameTracker``)
    map_drift_noise : attitude method "rigid" only: the EKF/UKF's attitude measurement noise
        adds the map frame's drift covariance of the last fit (the consider term of
        ``map_drift_consider``), so that a measurement in a map that has drifted counts less
        against the dynamics (:meth:`BackEnd._with_map_drift`, notes §55); it keeps that
        drift also where ``map_drift_consider`` is off, so bridged points carry it too
    """

    n_rad_s: float
    dt_s: float
    rig: RigGeometry
    attitude_method: Literal["triad", "quest", "rigid"] = "triad"
    noise_mode: Literal["paper", "propagated"] = "paper"
    kf: KFTuning = field(default_factory=KFTuning)
    rotation: RotationTuning = field(default_factory=RotationTuning)
    initial_frame_ids: tuple[int, int, int] | None = None
    reframe_ids: tuple[int, int, int] | None = None
    assumed_com_feat0_m: np.ndarray | None = None
    initial_state: InitialState | None = None
    omega_init_frames: int = 5
    com_prior: Literal["paper", "extent"] = "paper"
    com_depth_over_width: float = 1.0
    kf_h_attitude: Literal["measured", "predicted"] = "measured"
    reidentify: bool = False
    remap_after_reframe: bool = True
    loop_closure: bool = False
    map_adjust: bool = False
    kf_refilter: bool = False
    rot_refilter: bool = False
    rot_refilter_growth: float = 0.25
    rot_refilter_min_move_deg: float = np.inf
    map_drift_consider: bool = False
    closure_seed: int = 0
    map_drift_noise: bool = False


@dataclass(frozen=True)
class _Record:
    """One update of the filters as it was made (``kf_refilter``, ``rot_refilter``): what
    forms eq. (17) and the measured attitude again from the map as it stands later.  ids
    (N,) the fit's points; p_cam (N, 3) [m] their observations; rho (N, 3) [m, LVLH] eq.
    (16); w (N,) the rigid fit's weights; R_lvlh_from_cam, R_cam_from_eci (3, 3); R_kf
    (3, 3) [m²], C_gain (3, 3) and R_rot (3, 3) [rad²] as passed, or None."""

    t: float
    ids: np.ndarray
    p_cam: np.ndarray
    rho: np.ndarray
    w: np.ndarray
    R_lvlh_from_cam: np.ndarray
    R_kf: np.ndarray | None
    C_gain: np.ndarray | None
    R_cam_from_eci: np.ndarray
    R_rot: np.ndarray | None


@dataclass(frozen=True)
class StepEstimate:
    """One step's output.  Filters not yet initialised are None; NIS NaN without update.

    q_triad, q_quest, q_rigid : (4,) measured q_tgt_from_eci or None
    ekf_P_consider, ukf_P_consider : (11, 11) consider covariance of the frame chain
        (:func:`chain_consider_covariance`) to add to the filter's P when the estimate is
        compared with the truth in Σf,0; None (zero) before a re-established frame (in
        "rigid" mode: of the map frame's drift, ``map_drift_consider``)
    kf_P_consider : (9, 9) the KF's (:func:`kf_chain_consider_covariance`; in "rigid" mode
        :func:`kf_map_drift_consider_covariance`), or None
    fit_ids, fit_X_feat0_m, fit_w : "rigid" mode, a frame with an attitude: the rigid fit's
        points (n,) under the ids of the frame handed in (before re-identification), their
        map coordinates (n, 3) [m, feat0] as the fit read them, and its weights (n,); else
        None.  For the evaluation (the map frame's turn against Σf,0, notes §56).
    """

    t: float
    n_features: int
    frame_k: int
    q_triad: np.ndarray | None
    q_quest: np.ndarray | None
    q_rigid: np.ndarray | None
    kf: KFState | None
    kf_nis: float
    ekf: RotState | None
    ekf_nis: float
    ukf: RotState | None
    ukf_nis: float
    ekf_P_consider: np.ndarray | None = None
    ukf_P_consider: np.ndarray | None = None
    kf_P_consider: np.ndarray | None = None
    fit_ids: np.ndarray | None = None
    fit_X_feat0_m: np.ndarray | None = None
    fit_w: np.ndarray | None = None


def kf_chain_sensitivity_update(S: np.ndarray, K: np.ndarray, H: np.ndarray,
                                M: np.ndarray) -> np.ndarray:
    """S⁺ (9, p) = (I − K H) S + K M: the sensitivity ∂x̂/∂φ of the KF estimate to a frozen
    frame-chain error φ after an update with gain K (9, 3) and H (3, 9); between updates
    S ← Φ S (eq. 24).  M (3, p) = ∂(z − H x)/∂φ at the true x
    (:func:`kf_chain_residual_jacobian`: φ = (δ, η_o), p = 6).  Example, δ alone (rad,
    feat0 = tgt axes), a map in the true frame: with the chain's C' = C exp([δ×]) in
    z = C' r̄ − ρ̄_i (eq. 17) and in H = [I, 0, −C'] (measured, or predicted by a rotational
    filter that converged to C'), z − H x = C [δ×](r̄ + b), i.e. M = −C [(r̄ + b)×] (0 while
    the frame is Σf,0 itself).  Its fixed point H S = M is S = [0; 0; [(r̄ + b)×]]: b
    converges to b + [(r̄ + b)×] δ with ρ untouched (a constant in tgt axes is what b is);
    before that — b along the spin axis converges over minutes (notes §2) — part of the
    offset sits in ρ, which S tracks."""
    return (np.eye(9) - K @ H) @ S + K @ M


def kf_chain_residual_jacobian(C: np.ndarray, lever_m: np.ndarray,
                               remapped: bool) -> np.ndarray:
    """M (3, 6) = ∂(z − H x)/∂(δ, η_o) of eq. (17) on a re-established frame whose frozen
    pose has the rotation error δ [rad] (FrameDefinition.chain_cov) and the origin error η_o
    [m] (its ``origin_cov``), tgt = feat0 axes, C = C_t^o.

    remapped (``FeatureFrameTracker._restart_map``): the points are mapped through the
    chain, X' = exp(−[δ×])(X − X_o) + X_o + η_o, so C' X' = C (X − X_o + exp([δ×])(X_o +
    η_o)) and, with C' in H as well, z − H x = C [η_o + δ × (X_o − o_r + b)]:
    M = [−C [lever×], C] with lever = X_o − o_r + b (``lever_m``) — the same for every
    point, a constant in tgt axes that b absorbs.
    Not remapped (averages kept from before the reframe, in the true frame): z − H x =
    C [δ × (r̄ + b)], M = [−C [lever×], 0] with lever = r̄ + b — exact only while the old
    samples dominate (the mixture drifts: notes §12)."""
    return np.hstack([-C @ skew(lever_m), C if remapped else np.zeros((3, 3))])


def kf_chain_consider_covariance(S: np.ndarray, phi_cov: np.ndarray) -> np.ndarray:
    """(9, 9) KF consider covariance S Σ_φ Sᵀ [m², (m/s)², m²] of a frozen frame-chain error
    φ ~ N(0, Σ_φ) (``FrameDefinition.consider_cov``: δ [rad], η_o [m]) with the sensitivity
    S (9, 6) of :func:`kf_chain_sensitivity_update`.  Schmidt consider term like
    :func:`chain_consider_covariance`: reported with the estimate, never fed back (φ is a
    bias that no measurement reveals, not white noise for R_kf)."""
    P = S @ phi_cov @ S.T
    return 0.5 * (P + P.T)


def kf_map_drift_consider_covariance(lever_m: np.ndarray, drift_cov: np.ndarray) -> np.ndarray:
    """(9, 9) KF consider covariance of the map frame's drift δ ~ N(0, drift_cov) [rad²]
    ("rigid" attitude; ``FeatureFrameTracker.map_drift_cov``), at the converged state.

    The fit holds its points where the cameras see them, so a map turned by δ about the
    fit's points X̄ (X' = X̄ + exp(−[δ×])(X − X̄)) moves no point in LVLH: ρ and ρ̇ of the
    mass centre are unchanged, but its map coordinates o_t' ≈ o_t − δ × (o_t − X̄) are
    off, and with them b = o_r − o_t (eq. 17): δb = δ × (o_t − X̄) = [lever×] δ with
    lever = X̄ − o_t = r̄ + b (``lever_m``: the lever arm of eq. 17's attitude term, r̄ the
    mean of the fit's points about o_r, unweighted).  So only the b block, L drift_cov Lᵀ
    with L = [lever×].  Like :func:`chain_consider_covariance`: reported, never fed back.
    """
    L = skew(np.asarray(lever_m, float))
    P = np.zeros((9, 9))
    P[6:9, 6:9] = L @ drift_cov @ L.T
    return 0.5 * (P + P.T)


def chain_consider_covariance(x: np.ndarray, chain_cov: np.ndarray) -> np.ndarray:
    """(11, 11) error-state covariance that a frozen frame-chain error δ ~ N(0, chain_cov)
    (FrameDefinition.chain_cov, rad², feat0 axes) gives a state x (12,) that has converged
    to the truth expressed in the frame feat0' with R_cam_from_feat0' = R_cam_from_feat0
    exp([δ×]): v' = (I − [δ×]) v, so δθ = −δ, δω = −[ω×] δ (ω' = ω + [ω×]δ) and
    δI = −D δ with D = ∂ratios((I − [δ×]) J (I − [δ×])ᵀ)/∂δ (forward differences).
    No measurement reveals δ (it is the reference the measurements carry): a Schmidt
    "consider" term — reported with the estimate, never fed back into the filter."""
    w = x[4:7]
    J = inertia_matrix(x[7:12])
    r0 = ratios_from_inertia(J)
    D = np.zeros((5, 3))
    h = 1e-7
    for a in range(3):
        d = np.zeros(3)
        d[a] = h
        M = np.eye(3) - skew(d)
        D[:, a] = (ratios_from_inertia(M @ J @ M.T) - r0) / h
    Jc = -np.vstack([np.eye(3), skew(w), D])                      # rows δθ, δω, δI
    P = Jc @ chain_cov @ Jc.T
    return 0.5 * (P + P.T)


class BackEnd:
    """Stateful driver of the stateless filters (section 3-5 pipeline of one target)."""

    def __init__(self, cfg: BackEndConfig):
        if cfg.attitude_method not in ("triad", "quest", "rigid"):
            raise ValueError(f"attitude_method must be 'triad', 'quest' or 'rigid', "
                             f"got {cfg.attitude_method!r}")
        if cfg.noise_mode not in ("paper", "propagated"):
            raise ValueError(f"noise_mode must be 'paper' or 'propagated', got {cfg.noise_mode!r}")
        if cfg.kf_h_attitude not in ("measured", "predicted"):
            raise ValueError(f"kf_h_attitude must be 'measured' or 'predicted', "
                             f"got {cfg.kf_h_attitude!r}")
        self.cfg = cfg
        self.tracker = FeatureFrameTracker(cfg.initial_frame_ids, cfg.reframe_ids,
                                           method=cfg.attitude_method,
                                           reidentify=cfg.reidentify,
                                           remap_after_reframe=cfg.remap_after_reframe,
                                           map_adjust=cfg.loop_closure and cfg.map_adjust,
                                           closure_seed=cfg.closure_seed)
        k = cfg.kf
        self.kf_filter = TranslationalKF(cfg.n_rad_s, k.Q1(), k.R_diag_m2 * np.eye(3),
                                         bias_sigma_m=k.z_bias_sigma_m,
                                         bias_tau_s=k.z_bias_tau_s)
        r = cfg.rotation
        self.P0_rot, Q_rot, self.R_rot = r.matrices(cfg.noise_mode)
        self.ekf_filter = RotationalEKF(Q_rot, self.R_rot, substeps=r.substeps)
        self.ukf_filter = RotationalUKF(Q_rot, self.R_rot, alpha=r.ukf_alpha, beta=r.ukf_beta,
                                        kappa=r.ukf_kappa, substeps=r.substeps)
        self.kf: KFState | None = None
        self.ekf: RotState | None = None
        self.ukf: RotState | None = None
        self._rot_started = False
        # a filter whose covariance stopped being PD stops (None from then on), the others
        # go on: name -> {"t", "error"}; written to feature_map.json, shown in the report
        self.failed: dict[str, dict] = {}
        self.assumed_com = (None if cfg.assumed_com_feat0_m is None
                            else np.asarray(cfg.assumed_com_feat0_m, float))
        self._att_buffer: list[tuple[float, np.ndarray]] = []
        # "rigid": the map frame's rotation covariance against Σf,0 at the last fit [rad²],
        # and that fit's lever arm r̄ + b̂ of the mass centre about its points [m, tgt axes]
        self._map_drift = np.zeros((3, 3))
        self._drift_lever = np.zeros(3)
        # ∂x̂_kf/∂δ (9, 3) of the frame chain's frozen error (kf_chain_sensitivity_update)
        self._kf_S: np.ndarray | None = None
        # kf_refilter, rot_refilter: every update as made (_log); the b prior the KF started
        # from; the log's length at the last rotational re-filter
        self._refilter = cfg.kf_refilter and self.tracker.map_adjust
        self._rot_refilter = cfg.rot_refilter and self.tracker.map_adjust \
            and cfg.initial_state is None
        self._log: list[_Record] = []
        self._kf_start: tuple[np.ndarray, np.ndarray] | None = None
        self._rot_refiltered_n = 0
        if cfg.com_prior not in ("paper", "extent"):
            raise ValueError(f"com_prior must be 'paper' or 'extent', got {cfg.com_prior!r}")
        s0 = cfg.initial_state
        # b prior: mean b0 (3,) [m] and covariance P_bb (3, 3) [m²], tgt axes
        self.b0 = np.zeros(3) if s0 is None else np.asarray(s0.b_tgt, float)
        self.P_bb = cfg.kf.P0_diag * np.eye(3)

    def _extent_prior(self, m: AttitudeMeasurement) -> None:
        """b0, P_bb from the points mapped when Σf,0 is built ("extent", module doc)."""
        X = np.array([p.mean for p in self.tracker.points.values()])      # (N, 3) feat0 [m]
        c = X.mean(axis=0)
        o_cam = -m.R(self.cfg.attitude_method).T @ m.origin_cam          # camera in feat0
        v = (c - o_cam) / np.linalg.norm(c - o_cam)
        Pv = np.eye(3) - np.outer(v, v)
        D = (X - c) @ Pv                                                  # across v
        U = np.linalg.svd(D, full_matrices=False)[2][0] if len(X) > 1 else np.zeros(3)
        w = float(np.ptp(D @ U)) if len(X) > 1 else 0.0
        h = 0.5 * self.cfg.com_depth_over_width * w
        s_floor2 = self.cfg.kf.P0_diag
        s_perp2 = max(float(np.mean(np.sum(D**2, axis=1))) / 2.0, s_floor2)
        self.b0 = -h * v
        self.P_bb = max(h * h, s_floor2) * np.outer(v, v) + s_perp2 * Pv

    # --- measurement construction -----------------------------------------------------------
    def _noise(self, frame: StereoFrame, m: AttitudeMeasurement, C: np.ndarray,
               R_lvlh_from_cam: np.ndarray, r_bar: np.ndarray, used: list[int],
               P_bb: np.ndarray | None = None, b0: np.ndarray | None = None):
        """(R_kf (3, 3) [m²], R_rot (3, 3) [rad²], R_coords (3, 3) [rad²]) propagated from
        cov_cam (module doc); R_coords is the part of R_rot from the rigid fit's averaged
        coordinates (zero for TRIAD/QUEST).

        r_bar (3,) [m]: mean lever arm of the used points about the assumed CoM (tgt axes);
        b0 (3,), P_bb (3, 3): the prior mean and spread of b [m, m²]; the measured attitude
        error acts on the lever arm r̄ + b0, and through P_bb's spread."""
        obs = {int(i): np.asarray(p, float) for i, p in zip(frame.ids, frame.p_cam)}
        cov = {int(i): c for i, c in zip(frame.ids, frame.cov_cam)}
        ids = sorted(obs)
        method = self.cfg.attitude_method
        G = self.tracker.sensitivity(obs, list(m.used_ids), method, ids)
        Sig = np.zeros((3 * len(ids), 3 * len(ids)))
        for j, i in enumerate(ids):
            Sig[3 * j:3 * j + 3, 3 * j:3 * j + 3] = cov[i]
        R_rot = G @ Sig @ G.T
        R_coords = np.zeros((3, 3))
        if method == "rigid":
            # the fit also reads the averaged coordinates X_j: δp_j ≡ −R δX_j to first order
            R_fit = m.R_cam_from_feat0_rigid
            fit_ids = [int(i) for i in m.used_ids]
            _, CX = self.tracker.coords(fit_ids)
            for i, CXi in zip(fit_ids, CX):
                if np.isfinite(CXi).all():
                    j = ids.index(i)
                    Gj = G[:, 3 * j:3 * j + 3] @ R_fit
                    R_coords = R_coords + Gj @ CXi @ Gj.T
            R_rot = R_rot + R_coords
        b0 = np.zeros(3) if b0 is None else np.asarray(b0, float)
        J = -C @ skew(r_bar + b0) @ G
        n = len(used)
        for j, i in enumerate(ids):
            if i in used:
                J[:, 3 * j:3 * j + 3] -= R_lvlh_from_cam / n
        _, Cx = self.tracker.coords(used)
        Cx = np.nan_to_num(Cx, nan=0.0).sum(axis=0) / n**2
        R_kf = J @ Sig @ J.T + C @ Cx @ C.T
        if P_bb is not None:
            # b uncertain: E[[δb×] R_θ [δb×]ᵀ] = Σ_k λ_k [e_k×] R_θ [e_k×]ᵀ, P_bb = Σ λ_k e_k e_kᵀ
            lam, E = np.linalg.eigh(0.5 * (P_bb + P_bb.T))
            for lk, ek in zip(np.clip(lam, 0.0, None), E.T):
                S = skew(ek)
                R_kf = R_kf + lk * C @ S @ R_rot @ S.T @ C.T
        return 0.5 * (R_kf + R_kf.T), 0.5 * (R_rot + R_rot.T), R_coords

    # --- the step ---------------------------------------------------------------------------
    def step(self, frame: StereoFrame, chaser: ChaserPose) -> StepEstimate:
        cfg = self.cfg
        t = float(frame.t)
        rigid = cfg.attitude_method == "rigid"
        frame = self.tracker.canonical(frame)       # re-identified ids (reidentify), in order
        fit = (None, None, None)                    # (ids as handed in, X, w) of the rigid fit
        m = self.tracker.process(frame, defer_mapping=rigid)
        if m is not None and self.assumed_com is None:
            self.assumed_com = self.tracker.centroid0_feat0.copy()
            if cfg.com_prior == "extent":
                self._extent_prior(m)
        # time update
        if self.kf is not None:
            kf = self.kf
            self.kf = self._guarded("kf", t, lambda: self.kf_filter.predict(kf, t - kf.t))
            if self._kf_S is not None:
                self._kf_S = self.kf_filter.discretise(t - kf.t)[0] @ self._kf_S   # Φ S
        for name, filt in (("ekf", self.ekf_filter), ("ukf", self.ukf_filter)):
            st = getattr(self, name)
            if st is not None:
                dt = t - st.t
                setattr(self, name, self._guarded(
                    name, t, lambda: filt.predict(st, dt, self._q_rot(st, dt))))
        kf_nis = ekf_nis = ukf_nis = np.nan
        q_triad = q_quest = q_rigid = None
        R_cam_from_chs = cfg.rig.R_cam_from_chs
        R_cam_from_eci = R_cam_from_chs @ chaser.R_chs_from_eci
        R_lvlh_from_cam = chaser.R_lvlh_from_chs @ R_cam_from_chs.T
        if m is None and len(frame.ids):
            self._bridge(frame, chaser, R_cam_from_eci, R_lvlh_from_cam)
        if m is not None:
            q_triad, q_quest, q_rigid = (
                None if R is None else quat_from_dcm(R.T @ R_cam_from_eci)      # eq. (26)
                for R in (m.R_cam_from_feat0_triad, m.R_cam_from_feat0_quest,
                          m.R_cam_from_feat0_rigid))
        R_att = None if m is None else m.R(cfg.attitude_method)
        R_kf = R_rot = None                     # None: the filters' fixed (paper) noise
        R_coords = np.zeros((3, 3))
        if R_att is not None:
            C = R_lvlh_from_cam @ R_att                                   # C_t^o, eq. (14)
            used = [i for i in m.used_ids]
            obs = {int(i): p for i, p in zip(frame.ids, frame.p_cam)}
            X, _ = self.tracker.coords(used)
            if rigid:                               # under the ids handed in
                back = self.tracker.handed_in
                w = self.tracker._weights(used)
                fit = (np.array([back.get(int(i), int(i)) for i in used], int), X.copy(),
                       np.ones(len(used)) if w is None else np.asarray(w, float))
            r = X - self.assumed_com                                      # r_i in Σr
            rho_i = self._rho_points(np.array([obs[i] for i in used]), chaser)  # eq. (16)
            z = np.mean(r @ C.T - rho_i, axis=0)                          # eq. (17)
            C_gain = None
            if cfg.noise_mode == "propagated":
                if cfg.kf_h_attitude == "predicted":
                    # gain from the rotational prediction at t, independent of this frame's
                    # attitude noise (module doc, "KF gain")
                    ref = self._rot_reference()
                    if ref is not None and abs(ref.t - t) < 1e-9:
                        C_gain = R_lvlh_from_cam @ R_cam_from_eci @ dcm_from_quat(
                            ref.q_eci_from_tgt)
                # z − H x carries C [δθ×](r̄ + b) with the measured C in H (module doc):
                # lever arm r̄ + b0 with b's prior spread P1,0[b] as noise — not the running
                # b̂ (that feeds back: b̂ diverged to −0.8 m on the paper scenario)
                R_kf, R_rot, R_coords = self._noise(frame, m, C, R_lvlh_from_cam,
                                                    r.mean(axis=0), used, self.P_bb,
                                                    b0=self.b0)
            q_meas_eci_from_tgt = quat_from_dcm(R_cam_from_eci.T @ R_att)
            M = None
            fr = self.tracker.current
            if fr is not None and fr.k > 0 and not rigid:
                # a re-established frame: z − H x = M (δ, η_o), its frozen pose error
                b_hat = self.b0 if self.kf is None else self.kf.x[6:9]
                remapped = self.tracker.remap_after_reframe
                arm = fr.origin_feat0 - self.assumed_com if remapped else r.mean(axis=0)
                M = kf_chain_residual_jacobian(C, arm + b_hat, remapped)
            if self._refilter or self._rot_refilter:
                w = self.tracker._weights(used)
                self._log.append(_Record(
                    t, np.array(used, int), np.array([obs[i] for i in used]), rho_i,
                    np.ones(len(used)) if w is None else w, R_lvlh_from_cam, R_kf, C_gain,
                    R_cam_from_eci, R_rot))
            kf_nis = self._kf_step(t, z, C, R_kf, M, C_gain)
            if rigid and self.kf is not None:
                self._drift_lever = r.mean(axis=0) + self.kf.x[6:9]
            ekf_nis, ukf_nis = self._rot_step(t, q_meas_eci_from_tgt,
                                              self._with_map_drift(R_rot))
        if rigid and m is not None:
            # map with the UKF's updated attitude (FeatureFrameTracker.map_pending); a new
            # point's map drift adds that attitude's covariance and the fit's error from its
            # points' own averaged coordinates (a bias while they are in view, which the
            # filter takes for white noise) — or, before the filters run, the measured one's
            ref = self._rot_reference()
            if ref is not None:
                R_map, att_cov = R_cam_from_eci @ dcm_from_quat(ref.q_eci_from_tgt), \
                    ref.P[0:3, 0:3] + R_coords
            else:
                R_map, att_cov = None, self.R_rot if R_rot is None else R_rot
            drift = self.tracker.map_pending(R_map, att_cov)
            if (cfg.map_drift_consider or cfg.map_drift_noise) and drift is not None:
                self._map_drift = drift                          # of this frame's fit
            if cfg.loop_closure and ref is not None:
                lc = self.tracker.close_loop()
                if lc is not None:
                    self._follow_closure(lc)
        Pc = {"ekf": None, "ukf": None, "kf": None}
        fr = self.tracker.current
        if fr is not None and fr.k > 0 and not rigid:
            for name, st in (("ekf", self.ekf), ("ukf", self.ukf)):
                if st is not None:
                    Pc[name] = chain_consider_covariance(st.x, fr.chain_cov)
            if self.kf is not None and self._kf_S is not None:
                Pc["kf"] = kf_chain_consider_covariance(self._kf_S, fr.consider_cov())
        if rigid and cfg.map_drift_consider and self._map_drift.any():
            # the map frame's drift against Σf,0 (FeatureFrameTracker.map_drift_cov): the
            # same Schmidt consider term as a re-established frame's, reported, not fed back
            for name, st in (("ekf", self.ekf), ("ukf", self.ukf)):
                if st is not None:
                    Pc[name] = chain_consider_covariance(st.x, self._map_drift)
            if self.kf is not None:
                Pc["kf"] = kf_map_drift_consider_covariance(self._drift_lever, self._map_drift)
        return StepEstimate(t=t, n_features=len(frame.ids), ekf_P_consider=Pc["ekf"],
                            ukf_P_consider=Pc["ukf"], kf_P_consider=Pc["kf"],
                            frame_k=-1 if m is None else m.frame_k,
                            q_triad=q_triad, q_quest=q_quest, q_rigid=q_rigid,
                            kf=self.kf, kf_nis=kf_nis,
                            ekf=self.ekf, ekf_nis=ekf_nis, ukf=self.ukf, ukf_nis=ukf_nis,
                            fit_ids=fit[0], fit_X_feat0_m=fit[1], fit_w=fit[2])

    def _with_map_drift(self, R_rot: np.ndarray | None) -> np.ndarray | None:
        """The rotational filters' measurement noise R_rot [rad²] with ``map_drift_noise``:
        plus the map frame's drift covariance of the last fit (:meth:`FeatureFrameTracker.
        map_drift_cov`, Σf,0 axes), the error of the frame this attitude is measured in.
        It is a bias shared by the frames until their points turn over, not white noise,
        so this only weighs the measurement down where the map has drifted: the filters
        lean on the dynamics there, and new points are mapped with an attitude that follows
        the map's drift less.  Not in the record the re-filters run over: after a map
        adjustment the attitudes are re-fitted to a map with other drifts.  Measured (512²,
        seed 2014, 300 s, three loop-closure seeds; notes §55): UKF attitude max over
        50–300 s 0.64 / 0.72 / 0.76° → 0.46 / 0.43 / 0.69° per axis, but over 25–50 s,
        before the dynamics are known, 1.21 → 2.23°; only after the first loop closure it
        was worse (z 1.04° on one seed).  One stream, so off by default."""
        if R_rot is None or not self.cfg.map_drift_noise or not self._map_drift.any():
            return R_rot
        return R_rot + self._map_drift

    def _follow_closure(self, lc: LoopClosure) -> None:
        """The recent part of the map moved by X -> D X + d (``close_loop``): the axes the
        filters measure in turn by D.  Their instantaneous states are expressed in the new
        axes (the measurements of the next frames see the same target, so nothing jumps):
          attitude  R_eci_from_tgt' = R_eci_from_tgt Dᵀ, so q' = q ⊗ q(Dᵀ) and δθ' = D δθ
                    (q̂ ⊗ exp(δθ) = q, rotational module);
          rate      ω' = D ω, δω' = D δω;
          inertia   kept.  The ratios are learnt from the whole record, in the axes the map
                    had over it, which the closures pull back towards the first ones; D
                    undoes only the current drift.  Rotating them by D as well (J' = D J Dᵀ)
                    gave inertia errors of 0.122 / 0.070 against 0.023 / 0.041 kept, on two
                    300 s measurement sets (notes §15, the earlier rival test; 0.035 /
                    0.051 now, 0.046 / 0.053 without closures);
          KF        ρ, ρ̇ unchanged (LVLH); the CoM is a point of the moved map,
                    o_t' = D o_t + d, and o_r stays, so b' = o_r − o_t' = D b + (I − D) o_r − d,
                    δb' = D δb; the prior b0 and P_bb (lever arm of R_kf) likewise.
                    After a map adjustment (``lc.R_map``) the map moved non-rigidly, and the
                    mass centre, a point of the whole body, follows the rigid fit of every
                    adjusted point instead of the points in view.
        (D, d) itself is known exactly; what the filters' P cannot know is that the moved
        map is itself uncertain: the registration's residual scatter (``cov_theta`` about the
        matched points' centroid c, ``cov_t``) is added to the attitude block and, through
        the lever arm o_t − c, to b's (small at the gain applied; a heuristic inflation).
        The TRIAD/QUEST diagnostic frames of the rigid method are not moved: their attitude
        (estimates.csv triad_q / quest_q) is off by the corrections applied.  After a map
        adjustment the re-filters may form the filters anew instead of these turns
        (``_refilter_rot``, ``_refilter_kf``)."""
        D, d = lc.R, lc.t
        o_r = self.assumed_com
        q_DT = quat_from_dcm(D.T)
        for name in ("ekf", "ukf"):
            st = getattr(self, name)
            if st is None:
                continue
            x = st.x.copy()
            x[0:4] = qmul(st.x[0:4], q_DT)
            x[4:7] = D @ st.x[4:7]
            T = np.eye(11)
            T[0:3, 0:3] = T[3:6, 3:6] = D
            P = T @ st.P @ T.T
            P[0:3, 0:3] += lc.cov_theta
            setattr(self, name, RotState(t=st.t, x=x, P=0.5 * (P + P.T)))
        # the log re-fitted once for both re-filters (the KF's always runs on an adjustment)
        refit = self._refit_log() if lc.R_map is not None and self._refilter else None
        if lc.R_map is not None and self._rot_refilter:
            self._refilter_rot(refit, lc.angle_deg)   # the EKF/UKF formed anew in the map
        if lc.R_map is not None and self._refilter and self._refilter_kf(refit):
            return                           # the KF formed anew in the adjusted map
        if lc.R_map is not None:            # map adjustment: the body as a whole moved so
            D, d = lc.R_map, lc.t_map        # (notes §25: b 30 / 39 / 22 -> 5 / 10 / 2 mm)
        if self.kf is not None and o_r is not None:
            x = self.kf.x.copy()
            x[6:9] = D @ x[6:9] + (np.eye(3) - D) @ o_r - d
            T = np.eye(9)
            T[6:9, 6:9] = D
            P = T @ self.kf.P @ T.T
            L = skew(o_r - self.kf.x[6:9] - lc.centroid)       # o_t about the matched points
            P[6:9, 6:9] += lc.cov_t + L @ lc.cov_theta @ L.T
            P_xbeta = None if self.kf.P_xbeta is None else T @ self.kf.P_xbeta
            self.kf = replace(self.kf, x=x, P=0.5 * (P + P.T), P_xbeta=P_xbeta)
            if self._kf_S is not None:
                self._kf_S = T @ self._kf_S
        if o_r is not None:
            self.b0 = D @ self.b0 + (np.eye(3) - D) @ o_r - d
            self.P_bb = D @ self.P_bb @ D.T

    def _rho_points(self, p_cam: np.ndarray, chaser: ChaserPose) -> np.ndarray:
        """ρ_i (N, 3) [m, LVLH] of points p_cam (N, 3) [m, cam], eq. (16)."""
        rig = self.cfg.rig
        return (p_cam @ rig.R_cam_from_chs + rig.p_cam_chs) @ chaser.R_lvlh_from_chs.T

    def _bridge(self, frame: StereoFrame, chaser: ChaserPose, R_cam_from_eci: np.ndarray,
                R_lvlh_from_cam: np.ndarray) -> None:
        """No frame can be held this step (the points that map to Σf,0 are all out of view):
        give the tracker feat0 coordinates of this frame's points from the predicted state so
        that the next step re-establishes a frame on them (FeatureFrameTracker.bridge).

        Attitude from the UKF's prediction, Ĉ = C_t^o = R_lvlh_from_cam R̂_cam_from_feat0;
        position from the KF's predicted measurement ẑ = H x̂ = ρ̂ − Ĉ b̂ (eq. 17: the
        combination the KF is measured on, so the best-known one), hence for each point
        r_i = Ĉᵀ (ẑ + ρ_i) and X_i = o_r + r_i.  Before the filters run (start-up) the
        attitude is the start-up line fit's through the attitudes buffered so far, carried to
        t (:meth:`_startup_prediction`): a cold start whose few points turn out of view, or
        lie on one line, before ``omega_init_frames`` attitudes would otherwise never
        measure again; with fewer than two buffered attitudes nothing happens."""
        ref = self._rot_reference()
        if ref is None:
            ref = self._startup_prediction(float(frame.t))
        if ref is None or self.kf is None or self.assumed_com is None:
            return
        C = R_lvlh_from_cam @ R_cam_from_eci @ dcm_from_quat(ref.q_eci_from_tgt)  # Ĉ, eq. 14
        x = self.kf.x
        z_hat = x[0:3] - C @ x[6:9]                                       # H x̂, eq. (17)
        if self.kf.beta is not None:
            z_hat = z_hat + self.kf.beta                                  # + the bias β̂
        rho_i = self._rho_points(np.asarray(frame.p_cam, float), chaser)
        X = self.assumed_com + (z_hat + rho_i) @ C                        # o_r + Ĉᵀ(ẑ + ρ_i)
        self.tracker.bridge(frame.ids, X, frame.t, self._map_drift + ref.P[0:3, 0:3])

    def _startup_prediction(self, t: float) -> RotState | None:
        """Before the rotational filters start: the start-up line fit through the buffered
        attitudes (:meth:`_start_from`, P0 plus the fit's covariance) predicted to t [s] by
        the UKF's model, or None with fewer than two buffered attitudes or if the
        prediction fails."""
        if len(self._att_buffer) < 2:
            return None
        st = self._start_from(self._att_buffer)
        dt = t - st.t
        try:
            return self.ukf_filter.predict(st, dt, self._q_rot(st, dt)) if dt > 0 else st
        except CovarianceError:
            return None

    def _guarded(self, name: str, t: float, update):
        """update() -> the filter's new state; on CovarianceError, or a floating-point
        overflow (a diverged filter: its state or covariance past 1e308), the filter stops
        (None) and the failure is recorded in ``self.failed`` — the other filters go on."""
        try:
            with np.errstate(over="raise"):
                return update()
        except CovarianceError as exc:
            self.failed[name] = {"t": float(t), "error": str(exc)}
        except FloatingPointError as exc:
            self.failed[name] = {"t": float(t), "error": f"{name} t={t:.3f}s: numerical "
                                                        f"overflow ({exc}): it diverged"}
        return None

    def _rot_reference(self) -> RotState | None:
        """The rotational estimate that maps and bridges: the UKF, or the EKF if it failed."""
        return self.ukf if self.ukf is not None else self.ekf

    def _q_rot(self, s: RotState, dt: float) -> np.ndarray | None:
        """Per-step rotational process noise (11, 11), or None for the filter's constant Q.

        "inertia" model (propagated mode only): Q_proc (the constant floor) plus
        gain × G P_II Gᵀ on δθ/δω (``inertia_process_noise``), from this filter's own state.
        """
        r = self.cfg.rotation
        if self.cfg.noise_mode != "propagated" or r.propagated_q_model == "constant":
            return None
        if r.propagated_q_model != "inertia":
            raise ValueError(f"propagated_q_model must be 'constant' or 'inertia', "
                             f"got {r.propagated_q_model!r}")
        Q_inertia = inertia_process_noise(s.x, s.P[6:11, 6:11], dt)
        return self.ekf_filter.Q_proc + r.inertia_q_gain * Q_inertia

    def _kf_step(self, t: float, z: np.ndarray, C: np.ndarray, R_kf,
                 M: np.ndarray | None = None, C_gain: np.ndarray | None = None) -> float:
        """KF update on eq. (17); initialises on the first call.  Returns NIS (3 dof).

        C : the measured C_t^o of the innovation's H; C_gain : the C_t^o of the gain and
        covariance update (the predicted attitude, ``kf_h_attitude``), None for C; M : (3, 6)
        ∂(z − H x)/∂(δ, η_o) of the frame chain's error, or None (no re-established frame):
        carries the sensitivity S (kf_chain_sensitivity_update).
        """
        if "kf" in self.failed:
            return np.nan
        if self.kf is None:
            self._kf_start = (self.b0.copy(), self.P_bb.copy())
            self.kf = self.kf_filter.start(t, *self._kf_prior(z, C, self.b0, self.P_bb))
            self._kf_S = np.zeros((9, 6))
        kf = self.kf
        out = self._guarded("kf", t, lambda: self.kf_filter.update(
            kf, z, C, R_kf, R_lvlh_from_tgt_gain=C_gain))
        if out is not None:
            H = measurement_matrix(C if C_gain is None else C_gain)      # the gain's H
            self._kf_S = kf_chain_sensitivity_update(
                self._kf_S, out[1].K, H, np.zeros((3, 6)) if M is None else M)
        self.kf = None if out is None else out[0]
        return np.nan if out is None else out[1].nis

    def _kf_prior(self, z: np.ndarray, C: np.ndarray, b0: np.ndarray, P_bb: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The KF's start (x0 (9,), P0 (9, 9)) on its first measurement z with attitude C."""
        s0 = self.cfg.initial_state
        P0 = self.cfg.kf.P0_diag * np.eye(9)
        if s0 is not None:
            x0 = np.concatenate([s0.rho_lvlh, s0.rhodot_lvlh, s0.b_tgt])
        else:
            x0 = np.concatenate([z + C @ b0, np.zeros(3), b0])             # eq. 17, ρ̇ = 0
        if self.cfg.com_prior == "extent":
            J = np.vstack([C, np.zeros((3, 3)), np.eye(3)])                # δρ0 = C δb0 + n
            P0[6:, 6:] = 0.0
            P0 = P0 + J @ P_bb @ J.T
        return x0, P0

    def _refilter_kf(self, refit: tuple | None = None) -> bool:
        """``kf_refilter``: the map was just adjusted; run the KF again over every update it
        has made, from its start, with eq. (17) formed anew from the adjusted coordinates.

        Why: the KF's b is the mass centre in map coordinates, learnt from z = mean(C r_i −
        ρ_i) over points whose coordinates each generation got from the fit that mapped
        it — its translation too, so a generation mapped in a sparse phase sits off by a
        common shift (notes §26: 14–24 mm along the spin axis on seed 7, 512²), and z
        with it.  Along the spin axis the KF tells b from ρ only through the CW dynamics
        and the axis' nutation, so it keeps such an offset long after the adjustment has
        pulled that generation back.  Following the whole map's rigid move cannot undo a
        shift of one generation; forming every z again can.  Each record's attitude is the
        weighted rigid fit of its observations to the adjusted coordinates (``rigid_fits``,
        all records in one batch, and the filter in one loop, ``filter_records``: the
        history grows with the run and is filtered again at every adjustment); the noise
        and the gain's attitude are kept as they were.  The b prior is the one the KF
        started from: the adjustment holds the first keyframe, the frame it was set in.
        Returns False (the KF kept, to follow the move) when no record can be formed or
        the filter fails on the way.  ``refit``: :meth:`_refit_log`'s result when the
        caller has it."""
        if self._kf_start is None or self.assumed_com is None or self.kf is None:
            return False
        b0, P_bb = self._kf_start
        F = self.kf_filter
        recs, keeps, X, fits = self._refit_log() if refit is None else refit
        use = [j for j, fit in enumerate(fits) if fit is not None]
        if not use:
            return False
        C = np.array([recs[j].R_lvlh_from_cam @ fits[j][0] for j in use])          # eq. (14)
        z = np.array([c @ (X[j].mean(axis=0) - self.assumed_com)                    # eq. (17)
                      - recs[j].rho[keeps[j]].mean(axis=0) for c, j in zip(C, use)])
        R = np.array([F.R_meas if recs[j].R_kf is None else recs[j].R_kf for j in use])
        C_gain = np.array([c if recs[j].C_gain is None else recs[j].C_gain
                           for c, j in zip(C, use)])
        t = np.array([recs[j].t for j in use])
        try:
            kf = F.filter_records(F.start(t[0], *self._kf_prior(z[0], C[0], b0, P_bb)),
                                  t, z, C, R, C_gain)
        except (CovarianceError, np.linalg.LinAlgError):
            return False
        if self.kf.t > kf.t:
            kf = F.predict(kf, self.kf.t - kf.t)
        self.kf = kf
        self.b0, self.P_bb = b0.copy(), P_bb.copy()
        self._kf_S = np.zeros((9, 6))
        return True

    def _refit_log(self) -> tuple[list[_Record], list[list[int]], list[np.ndarray], list]:
        """Every logged update's observations fitted to the map as it stands: (the records
        with at least three points still mapped (under their aliases), those points' row
        indices, their coordinates (N, 3) [m, feat0], the weighted rigid fits
        (R_cam_from_feat0, origin) or None), the fits in one batch (``rigid_fits``)."""
        tr = self.tracker
        recs, keeps, X = [], [], []
        for rec in self._log:
            ids = [tr.alias.get(int(i), int(i)) for i in rec.ids]
            keep = [k for k, i in enumerate(ids) if i in tr.points]
            if len(keep) >= 3:                  # (the coords' covariances are not needed)
                recs.append(rec)
                keeps.append(keep)
                X.append(np.array([tr.points[ids[k]].mean for k in keep]))
        fits = rigid_fits(X, [r.p_cam[k] for r, k in zip(recs, keeps)],
                          [r.w[k] for r, k in zip(recs, keeps)])
        return recs, keeps, X, fits

    def _refilter_rot(self, refit: tuple | None = None, moved_deg: float = 0.0) -> bool:
        """``rot_refilter``: the map was just adjusted; run the EKF and UKF again from their
        start over every attitude update they have made, each attitude the weighted rigid
        fit of its observations to the adjusted coordinates (``rigid_fits``, one batch).

        Why: the inertia ratios carry no process noise, so they keep whatever the first
        minute's attitudes taught them.  Those came from a young map, whose coordinate errors
        stay while their points are in view: the rigid fit's error is correlated over
        seconds (2 s means scatter 2.2× what white noise would give) and comes back with the
        revolution.  The filters take it for white noise and settle on ratios 2–5σ off
        (notes §30).  Fitted to the adjusted map the same observations give attitudes with
        less of that error.  The stated noise of each update is kept as it was, the start-up
        line fit (``_attitude_fit``) is formed again from the re-fitted first attitudes, and
        the per-step process noise is the filter's own (``_q_rot``).  A re-fitted attitude
        whose innovation fails ``REFILTER_NIS_GATE`` is left out: a record of 3–6 points,
        fitted to coordinates the adjustment moved, can be tens of degrees off, which its
        stated noise (set for the map it was measured on) does not cover; on seed 23 such
        records took the ratios 0.07–0.14 off (notes §30).  The online filters have no
        such gate: there, the outlier test of the rigid fit itself (``_rigid_gated``) acts.
        Each filter's result replaces its online state, which followed the points in view;
        a filter that fails on the way keeps its online state, one that had stopped stays
        stopped, and too few records keep both (returns False when none was replaced).
        One predict per record: across a frame without one (a bridge, a record with fewer
        than three points still mapped) the constant floor of the process noise is added
        once, where the online filter added it per frame.  Runs when the record has grown
        by ``rot_refilter_growth`` since the last attempt, or when the adjustment moved the
        points in view by ``moved_deg`` ≥ ``rot_refilter_min_move_deg``: otherwise the
        filters follow that move (``_follow_closure``), as if their attitude had matched
        those points' map axes before it.  It lags them: where the view's points drifted
        over the last seconds the filter had followed part of the drift, and turning it by
        the whole correction overshoots (512², seed 2014, 131.4 s: the view's error against
        Σf,0 fell 0.54° → 0.14°, the UKF's rose 0.18° → 0.76°; notes §31).  The larger the
        move, the larger that error can be.  The start-up's first attitudes are not gated.
        ``refit``: :meth:`_refit_log`'s result when the caller has it."""
        cfg = self.cfg
        n = len(self._log)
        due = (n >= (1.0 + cfg.rot_refilter_growth) * self._rot_refiltered_n
               or moved_deg >= cfg.rot_refilter_min_move_deg)
        if not self._rot_started or not due:
            return False
        self._rot_refiltered_n = n
        recs, _, _, fits = self._refit_log() if refit is None else refit
        use = [j for j, fit in enumerate(fits) if fit is not None]
        n_init = max(2, cfg.omega_init_frames)
        if len(use) <= n_init:
            return False
        q = [quat_from_dcm(recs[j].R_cam_from_eci.T @ fits[j][0]) for j in use]   # eq. (26)
        t = [recs[j].t for j in use]
        start = self._start_from(list(zip(t[:n_init], q[:n_init])))   # the start-up, re-formed
        done = {}
        for name, filt in (("ekf", self.ekf_filter), ("ukf", self.ukf_filter)):
            online = getattr(self, name)
            if online is None:                        # a filter that stopped stays stopped
                continue
            st = start
            try:
                for k in range(n_init, len(use)):
                    dt = t[k] - st.t
                    st = filt.predict(st, dt, self._q_rot(st, dt))
                    new, inno = filt.update(st, q[k], recs[use[k]].R_rot)
                    if inno.nis <= REFILTER_NIS_GATE:
                        st = new
                dt = online.t - st.t                  # 0 unless this frame's record is out
                done[name] = filt.predict(st, dt, self._q_rot(st, dt)) if dt > 1e-9 else st
            except (CovarianceError, np.linalg.LinAlgError):
                pass                                  # this one's online state is kept
        for name, st in done.items():
            setattr(self, name, st)
        return bool(done)

    def _rot_step(self, t: float, q_meas: np.ndarray, R_rot) -> tuple[float, float]:
        cfg = self.cfg
        if not self._rot_started:
            s0 = cfg.initial_state
            ratios0 = np.asarray(cfg.rotation.inertia_ratios0, float)
            if s0 is not None:
                r0 = ratios0 if s0.inertia_ratios is None else np.asarray(s0.inertia_ratios)
                self.ekf = RotState.from_parts(t, s0.q_tgt_from_eci, s0.omega_tgt, r0,
                                               self.P0_rot)
            else:
                self._att_buffer.append((t, q_meas))
                if len(self._att_buffer) < max(2, cfg.omega_init_frames):
                    return np.nan, np.nan
                self.ekf = self._start_from(self._att_buffer)
                self.ukf = self.ekf
                self._rot_started = True
                return np.nan, np.nan
            self.ukf = self.ekf
            self._rot_started = True
        nis = []
        for name, filt in (("ekf", self.ekf_filter), ("ukf", self.ukf_filter)):
            st = getattr(self, name)
            out = None if st is None else self._guarded(
                name, t, lambda: filt.update(st, q_meas, R_rot))
            setattr(self, name, None if out is None else out[0])
            nis.append(np.nan if out is None else out[1].nis)
        return nis[0], nis[1]

    def _start_from(self, buffer: list[tuple[float, np.ndarray]]) -> RotState:
        """The rotational filters' start at the last buffered time (rendered mode): the line
        fit's attitude and rate (``_attitude_fit``), the tuning's initial ratios, P0 plus
        the fit's covariance."""
        q_end, omega, P_fit = self._attitude_fit(buffer)
        return RotState.from_parts(buffer[-1][0], qconj(q_end), omega,
                                   np.asarray(self.cfg.rotation.inertia_ratios0, float),
                                   self.P0_rot + P_fit)

    def _attitude_fit(self, buffer: list[tuple[float, np.ndarray]]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start-up of the rotational filters from the buffered attitudes (rendered mode).

        θ_k = log(q_0⁻¹ ⊗ q_k) (tgt axes, q = q_eci_from_tgt) is fitted per axis by least
        squares as θ_k = a + ω τ_k, τ_k = t_k − t_0 (ω constant over the window; torque-free
        nutation is slow against ~1 s).  The scatter about the line, σ_j² (N − 2 dof), gives
        the fit covariance of (θ(τ_N), ω_j): σ_j² [[1/N + d²/S, d/S], [d/S, 1/S]],
        d = τ_N − τ̄, S = Σ(τ_k − τ̄)².  With 1.5° attitude noise a two-point difference over
        0.4 s has σ_ω ≈ 5.3 °/s; the fit through 15 frames (0.1 s) 0.9 °/s.  Rendered demo
        (512²): the old 5-frame difference started 5.7 °/s off with σ 0.5 °/s (EKF NEES 10⁴);
        the 15-frame fit 2.4 °/s off with σ 1.7 °/s.
        Returns q_eci_from_tgt at the last time (4,), ω_tgt (3,) [rad/s] and P_fit (11, 11)
        [rad², rad²/s²] (attitude–rate block only) to add to P0.
        """
        ts = np.array([b[0] for b in buffer])
        qs = np.array([b[1] for b in buffer])
        tau = ts - ts[0]
        th = qlog(qmul(qconj(qs[0])[None, :], qs))                          # (N, 3) [rad]
        N = len(tau)
        A = np.column_stack([np.ones(N), tau])
        coef, *_ = np.linalg.lstsq(A, th, rcond=None)                        # (2, 3)
        omega = coef[1]
        q_end = qmul(qs[0], qexp(coef[0] + omega * tau[-1]))
        P_fit = np.zeros((11, 11))
        if N > 2:
            sig2 = np.sum((th - A @ coef) ** 2, axis=0) / (N - 2)            # (3,) [rad²]
            S = np.sum((tau - tau.mean()) ** 2)
            d = tau[-1] - tau.mean()
            for j in range(3):
                P_fit[j, j] = sig2[j] * (1.0 / N + d * d / S)
                P_fit[j, 3 + j] = P_fit[3 + j, j] = sig2[j] * d / S
                P_fit[3 + j, 3 + j] = sig2[j] / S
        return q_end, omega, P_fit

    def feature_map(self) -> dict:
        """feature_map.json content (ids, assumed CoM, averaged coordinates, reframes,
        bridges, filter failures)."""
        return {**self.tracker.to_json(self.assumed_com), "filter_failures": self.failed}


__all__ = ["BackEnd", "BackEndConfig", "InitialState", "KFTuning", "RotationTuning",
           "StepEstimate", "NE", "chain_consider_covariance", "kf_chain_consider_covariance",
           "kf_map_drift_consider_covariance",
           "kf_chain_residual_jacobian", "kf_chain_sensitivity_update"]
