"""Scenario files: TOML read into frozen, typed models that reject anything doubtful.

``load_scenario(path)`` returns a :class:`Scenario`; every problem is reported as one
:class:`ScenarioError` naming the file, the key's dotted path and the reason.  Unknown keys,
wrong types, missing values and physically impossible values are all rejected: a typo in a
scenario must never be silently ignored.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, ValidationError, field_validator,
                      model_validator)

PACKAGE_DIR = Path(__file__).resolve().parent
PAPER_SCENARIO = PACKAGE_DIR / "paper2014.toml"


class ScenarioError(ValueError):
    """A scenario file could not be used; the message names the file, the key and the fix."""


PosFloat = Annotated[float, Field(gt=0.0)]
NonNegFloat = Annotated[float, Field(ge=0.0)]
Vec3 = tuple[float, float, float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True,
                              validate_default=True)


MAX_FRAMES = 10_000_000          # a run's frames (arrays of this length are allocated)


class RunConfig(_Model):
    seed: Annotated[int, Field(ge=0)] = 0          # numpy's generators take no negative seed
    duration_s: Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
    camera_rate_hz: Annotated[float, Field(gt=0.0, allow_inf_nan=False)]

    @model_validator(mode="after")
    def _frames(self) -> "RunConfig":
        n = self.duration_s * self.camera_rate_hz
        if n >= MAX_FRAMES:
            raise ValueError(f"duration_s × camera_rate_hz = {n:.3g} frames; at most "
                             f"{MAX_FRAMES:.0e} (every frame is held in memory)")
        return self

    @property
    def dt_s(self) -> float:
        return 1.0 / self.camera_rate_hz

    @property
    def n_steps(self) -> int:
        """Number of camera frames, t = 0, dt, ..., <= duration."""
        return int(np.floor(self.duration_s * self.camera_rate_hz + 1e-9)) + 1


class EnvironmentConfig(_Model):
    mu_m3_s2: PosFloat = 3.986004418e14
    earth_radius_m: PosFloat = 6378137.0
    sun_dir_eci: Vec3
    earth_albedo: Annotated[float, Field(ge=0.0, le=1.0)] = 0.3
    earthshine: bool = True

    @field_validator("sun_dir_eci")
    @classmethod
    def _unit(cls, v: Vec3) -> Vec3:
        n = float(np.linalg.norm(v))
        if n < 1e-9:
            raise ValueError("sun direction must not be the zero vector")
        return tuple(float(x) / n for x in v)


class OrbitElements(_Model):
    a_km: PosFloat
    e: Annotated[float, Field(ge=0.0, lt=1.0)]
    i_deg: float
    raan_deg: float
    argp_deg: float
    mean_anomaly_deg: float


class OrbitConfig(_Model):
    target: OrbitElements
    chaser: OrbitElements


class ChaserConfig(_Model):
    attitude: Literal["lvlh"] = "lvlh"


class Feature(_Model):
    id: Annotated[int, Field(ge=0)]
    position_m: Vec3


class TargetModelConfig(_Model):
    """Parameters of the trimesh target model (rendered mode), body frame, metres.

    The bus walls span ``bus_size_m``; every face carries a raised panel frame standing
    ``frame_height_m`` proud of its wall, so the frame tops of the ±y faces sit at
    y = ±(bus_size_m[1]/2 + frame_height_m) — the -y one must be the plane of Table 2.
    """
    bus_size_m: Vec3 = (1.6, 1.94, 1.6)         # bus wall extent along body x, y, z
    frame_width_m: PosFloat = 0.06              # width of the panel-frame bars
    frame_height_m: PosFloat = 0.03             # how far the frame stands off the face
    frame_margin_m: NonNegFloat = 0.15          # inset of the frames on the faces without
                                                # Table 2 points (from the wall's edge)
    mli_crinkle_m: NonNegFloat = 0.004          # amplitude of the MLI blanket's wrinkles
    mli_grid: Annotated[int, Field(ge=1, le=6)] = 4   # midpoint subdivisions of the blanket
    wing_span_m: PosFloat = 3.0                 # each solar wing, along body x
    wing_chord_m: PosFloat = 1.2                # along body z
    wing_gap_m: PosFloat = 0.3                  # yoke length between bus wall and wing
    wing_thickness_m: PosFloat = 0.03
    wing_cells: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]] = (6, 3)
    solar_wings: bool = True
    antenna: bool = True
    antenna_diameter_m: PosFloat = 0.8          # dish on the +z face, facing +z
    antenna_mast_m: PosFloat = 0.35

    @model_validator(mode="after")
    def _fits(self):
        half = min(self.bus_size_m[0], self.bus_size_m[2]) / 2.0
        if self.antenna and self.antenna_diameter_m / 2.0 > 1.5 * half:
            raise ValueError("antenna_diameter_m is too large for the bus")
        if 2.0 * (self.frame_margin_m + self.frame_width_m) >= 2.0 * half:
            raise ValueError("frame_margin_m + frame_width_m leave no panel on the faces")
        return self


class TargetConfig(_Model):
    inertia_kg_m2: tuple[Vec3, Vec3, Vec3]
    omega0_deg_s: Vec3
    attitude0: Literal["lvlh"] = "lvlh"
    com_offset_b_mm: Vec3
    features: tuple[Feature, ...]
    model: TargetModelConfig = TargetModelConfig()

    @field_validator("inertia_kg_m2")
    @classmethod
    def _inertia(cls, v):
        J = np.asarray(v, dtype=float)
        if not np.allclose(J, J.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(J).max())):
            raise ValueError("inertia matrix must be symmetric")
        eig = np.linalg.eigvalsh(J)
        if eig.min() <= 0.0:
            raise ValueError(f"inertia matrix must be positive definite (eigenvalues {eig})")
        # Principal moments of a rigid body satisfy the triangle inequality.
        if eig[2] > eig[0] + eig[1] + 1e-9:
            raise ValueError(f"principal moments {eig} violate the triangle inequality")
        return v

    @field_validator("features")
    @classmethod
    def _features(cls, v):
        ids = [f.id for f in v]
        if len(set(ids)) != len(ids):
            raise ValueError(f"feature ids must be unique, got {ids}")
        if len(v) < 3:
            raise ValueError("at least three features are needed to build a frame")
        P = np.array([f.position_m for f in v])
        c = P - P.mean(axis=0)
        sv = np.linalg.svd(c, compute_uv=False)
        if sv[1] < 1e-6 * max(sv[0], 1e-12):
            raise ValueError("features are collinear: they cannot define a frame")
        return v

    @property
    def inertia(self) -> np.ndarray:
        return np.asarray(self.inertia_kg_m2, dtype=float)

    def feature_positions(self) -> dict[int, np.ndarray]:
        """Feature id -> position in the body frame [m]."""
        return {f.id: np.asarray(f.position_m, dtype=float) for f in self.features}


class CameraConfig(_Model):
    focal_length_mm: PosFloat
    pixel_size_um: PosFloat
    resolution_px: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    left_position_chs_m: Vec3
    right_position_chs_m: Vec3
    R_cam_from_chs: tuple[Vec3, Vec3, Vec3]
    pixel_noise_px: NonNegFloat = 0.5

    @field_validator("R_cam_from_chs")
    @classmethod
    def _rotation(cls, v):
        R = np.asarray(v, dtype=float)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("must be a proper rotation matrix (orthonormal, det +1)")
        return v

    @model_validator(mode="after")
    def _baseline(self):
        d = np.subtract(self.right_position_chs_m, self.left_position_chs_m)
        if np.linalg.norm(d) < 1e-6:
            raise ValueError("left and right camera positions coincide: baseline is zero")
        return self

    @property
    def focal_px(self) -> float:
        return self.focal_length_mm * 1e-3 / (self.pixel_size_um * 1e-6)


class FeatureLoss(_Model):
    id: int
    t_s: NonNegFloat


class SyntheticConfig(_Model):
    image_bounds: bool = True          # drop points outside either image
    visibility_culling: bool = False   # drop points on faces turned away from the camera
    feature_loss: tuple[FeatureLoss, ...] = ()


class KFConfig(_Model):
    P0_diag: PosFloat
    Q_diag: NonNegFloat
    # synthetic mode with propagated noise: Q1 in its place (None: Q_diag); rendered mode
    # keeps Q_diag, or Q_translation_rendered below (docs/estimation-notes.md §12)
    Q_diag_propagated: NonNegFloat | None = None
    # rendered mode: Q1's ρ, ρ̇ entries in Q_diag's place, b keeps Q_diag (None: Q_diag;
    # docs/estimation-notes.md §24)
    Q_translation_rendered: NonNegFloat | None = None
    # rendered mode: the KF carries a Gauss–Markov bias of eq. (17)'s z, σ [mm] and
    # correlation time [s] (estimators/translational.py; 0 mm: none; notes §24)
    z_bias_rendered_mm: NonNegFloat = 5.0
    z_bias_tau_rendered_s: PosFloat = 20.0
    R_diag_m2: PosFloat
    position_err0_mm: Vec3
    velocity_err0_mm_s: Vec3
    b0_mm: Vec3 = (0.0, 0.0, 0.0)
    com_prior_rendered: Literal["paper", "extent"] = "extent"   # rendered mode's b prior
    com_depth_over_width: PosFloat = 1.0    # "extent": CoM depth behind the seen face / its width
    # attitude of the KF's gain with propagated noise (back_end.py module doc): "measured"
    # (eq. 17 as written) or "predicted" (the rotational filter's prediction)
    h_attitude: Literal["measured", "predicted"] = "predicted"
    h_attitude_rendered: Literal["measured", "predicted"] = "predicted"


class RotationConfig(_Model):
    P0_attitude_omega_diag: PosFloat
    P0_inertia_diag: PosFloat
    Q_diag: NonNegFloat
    Q_attitude_omega_propagated_diag: NonNegFloat = 1e-9   # propagated mode only (δq13 units)
    propagated_q_model: Literal["constant", "inertia"] = "inertia"  # "inertia": floor + gain x
    inertia_q_gain: NonNegFloat = 1.0       # one-step effect of P_II (docs/estimation-notes §6, §13)
    R_diag: PosFloat
    attitude_err0_deg: Vec3
    omega_err0_deg_s: Vec3
    inertia_ratios0: tuple[float, float, float, float, float] = (1.0, 1.0, 0.0, 0.0, 0.0)
    omega_init_frames: Annotated[int, Field(ge=2)] = 15   # rendered start-up: attitudes fitted
    ukf_kappa: float = 0.0
    ukf_alpha: Annotated[float, Field(gt=0.0, le=1.0)] = 0.005
    ukf_beta: NonNegFloat = 3.0


class EstimationConfig(_Model):
    attitude_method: Literal["triad", "quest", "rigid"] = "triad"
    measurement_noise: Literal["paper", "propagated"] = "paper"
    # rendered mode's own choices (image-derived points: short tracks, noise per frame)
    attitude_method_rendered: Literal["triad", "quest", "rigid"] = "rigid"
    measurement_noise_rendered: Literal["paper", "propagated"] = "propagated"
    # "rigid" attitude only: a new feature id whose averaged coordinates coincide with a
    # lost mapped point is taken for that point (estimators/feature_frame.py)
    reidentify_mapped: bool = True
    # "triad"/"quest": a re-established frame restarts the averaged coordinates, so that the
    # map is learned in the frame the new chain measures in (estimators/feature_frame.py)
    remap_after_reframe: bool = True
    # "rigid" attitude only: register the points in view to the part of the map unseen for
    # a while and move the recent part onto it — loop closure (estimators/feature_frame.py)
    loop_closure: bool = True
    # with loop_closure: a registration records its old and young ids of one corner as twins
    # and the whole map — keyframe poses and points — is adjusted jointly
    # (estimators/map_adjust.py)
    map_adjust: bool = True
    # with map_adjust: each adjustment runs the KF again over its updates so far, eq. (17)
    # formed anew from the adjusted map (estimators/back_end.py, BackEnd._refilter_kf)
    kf_refilter: bool = True
    # with map_adjust: an adjustment runs the EKF and UKF again over their attitude updates
    # so far, each attitude re-fitted to the adjusted map, when the record has grown by
    # rotation_refilter_growth since the last time, or the adjustment moved the points in
    # view by rotation_refilter_min_move_deg or more (estimators/back_end.py, _refilter_rot)
    rotation_refilter: bool = True
    rotation_refilter_growth: NonNegFloat = 0.25
    rotation_refilter_min_move_deg: NonNegFloat = 0.2
    # "rigid" attitude only: the EKF/UKF covariance, and the KF's b block, are reported with
    # the map frame's drift against Σf,0 as a consider term (estimators/feature_frame.py,
    # map_drift_cov; estimators/back_end.py)
    map_drift_consider: bool = True
    # "rigid" attitude only: that drift covariance is added to the EKF/UKF's attitude
    # measurement noise (estimators/back_end.py, BackEnd._with_map_drift; notes §55)
    map_drift_noise: bool = False
    # "rigid" with loop_closure: the seed of the registration's RANSAC draws.  On seed
    # 2014's 512² measurements the UKF attitude maximum moves by up to 2x between seeds
    # (seed 7: 10 %; notes §45), so compare variants over several seeds, not on one run
    loop_closure_seed: Annotated[int, Field(ge=0)] = 0
    initial_frame_ids: tuple[int, int, int] | None = None
    reframe_ids: tuple[int, int, int] | None = None
    kf: KFConfig
    rotation: RotationConfig


class SensorConfig(_Model):
    """Physical camera sensor turning radiance into digital numbers (rendered mode).

    Radiometric chain in ``pipeline/sensor.py``: E = L π / (4 N²) with N = f / D,
    photons = E A_pix t λ / (h c), electrons = QE · photons (+ shot and read noise).
    """
    aperture_diameter_mm: PosFloat = 3.125      # f/8 at 25 mm: a sunlit white panel then
                                                # fills ~half the well in 0.2 ms
    exposure_s: PosFloat = 2.0e-4               # fixed exposure, or the first one with AE
    auto_exposure: bool = False
    auto_exposure_target: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.5  # of full scale
    auto_exposure_percentile: Annotated[float, Field(gt=0.0, le=100.0)] = 99.0
    # factor of the next exposure when the metered percentile is clipped (its level is then
    # unknown); None: auto_exposure_target, i.e. the plain rule with the level read as full
    # scale.  With a target near 1 (highlight metering: about 100 - percentile % of the lit
    # pixels clipped once settled) the plain rule would cut too slowly; 0.5 halves a frame
    auto_exposure_clipped_step: Annotated[float, Field(gt=0.0, lt=1.0)] | None = None
    exposure_min_s: PosFloat = 1.0e-6
    exposure_max_s: PosFloat = 0.1
    wavelength_nm: PosFloat = 550.0             # for the radiance -> photon conversion
    quantum_efficiency: Annotated[float, Field(gt=0.0, le=1.0)] = 0.6
    full_well_e: PosFloat = 20000.0
    read_noise_e: NonNegFloat = 5.0
    bit_depth: Literal[8, 10, 12, 14, 16] = 12
    psf_sigma_px: NonNegFloat = 0.0             # Gaussian optics blur, 1 sigma [px]

    @model_validator(mode="after")
    def _exposure_range(self):
        if not self.exposure_min_s <= self.exposure_s <= self.exposure_max_s:
            raise ValueError(f"exposure_s {self.exposure_s} must lie in [exposure_min_s, "
                             f"exposure_max_s] = [{self.exposure_min_s}, {self.exposure_max_s}]")
        return self


class RenderConfig(_Model):
    """Mitsuba settings of the rendered mode; ``sensor`` digitises the radiance."""
    resolution_px: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]] | None = None
    spp: Annotated[int, Field(gt=0)] = 16
    # Mitsuba's pixel sampler: "independent" (uniform random), or "stratified" /
    # "multijitter" (jittered strata: less anti-aliasing noise on edges at the same spp;
    # the counts must then fill the strata, see _sampler_counts)
    sampler: Literal["independent", "stratified", "multijitter"] = "independent"
    integrator: Literal["path", "direct"] = "path"
    max_depth: Annotated[int, Field(ge=1)] = 4
    roi_px: tuple[int, int, int, int] | None = None   # x0, y0, width, height
    variant: Literal["llvm_ad_rgb", "llvm_ad_mono", "cuda_ad_rgb",
                     "cuda_ad_mono"] = "llvm_ad_rgb"    # mono: panchromatic luminance
    threads: Annotated[int, Field(ge=0)] = 0           # 0: drjit's default (all cores)
    write_exr: bool = True                             # images/*/NNNNNN.exr (radiance)
    # Earthshine as a uniform-radiance Earth disc ("envmap": soft, but Monte Carlo noise on
    # glossy MLI at low spp) or as one directional light of the disc's normal irradiance
    # from the Earth's centre ("directional": noise-free, hard-shadowed approximation)
    earthshine_model: Literal["directional", "envmap"] = "directional"
    earthshine_map_px: tuple[Annotated[int, Field(ge=8)], Annotated[int, Field(ge=4)]] = (256, 128)
    earthshine_spp: Annotated[int, Field(gt=0)] | None = None   # Earth pass; None: spp // 4
    sensor: SensorConfig = SensorConfig()

    @property
    def earthshine_pass_spp(self) -> int:
        """Samples of the Earthshine pass: ``earthshine_spp``, or spp // 4 (at least 1)."""
        return self.earthshine_spp or max(1, self.spp // 4)

    @model_validator(mode="after")
    def _sampler_counts(self):
        """Mitsuba rounds a count its strata cannot hold up (with a warning): stratified
        needs a square, multijitter an r x ceil(n / r) grid, r = floor(sqrt(n))."""
        if self.sampler == "independent":
            return self
        earth = ("earthshine_spp" if self.earthshine_spp is not None
                 else "spp // 4 (the Earthshine pass's default count)")
        for name, n in (("spp", self.spp), (earth, self.earthshine_pass_spp)):
            r = math.isqrt(n)
            ok = r * r == n if self.sampler == "stratified" else r * -(-n // r) == n
            if not ok:
                need = ("a perfect square (1, 4, 9, 16, ...)" if self.sampler == "stratified"
                        else "r x ceil(n/r) with r = floor(sqrt(n)) (e.g. 4, 6, 8, 9, 12, 16)")
                raise ValueError(f"render.sampler = {self.sampler!r} needs a sample count that "
                                 f"is {need}; {name} is {n} (or use sampler = \"independent\")")
        return self

    @field_validator("roi_px")
    @classmethod
    def _roi(cls, v):
        if v is not None and (v[0] < 0 or v[1] < 0 or v[2] <= 0 or v[3] <= 0):
            raise ValueError("roi_px = [x0, y0, width, height] needs x0, y0 >= 0 and a "
                             "positive size")
        return v


class EvaluationConfig(_Model):
    convergence_s: PosFloat = 20.0
    rotation_window_s: tuple[NonNegFloat, NonNegFloat] = (50.0, 300.0)
    inertia_window_s: tuple[NonNegFloat, NonNegFloat] = (200.0, 250.0)

    @model_validator(mode="after")
    def _windows(self):
        for name in ("rotation_window_s", "inertia_window_s"):
            lo, hi = getattr(self, name)
            if hi <= lo:
                raise ValueError(f"{name}: end {hi} must be after start {lo}")
        return self


class MonteCarloConfig(_Model):
    """Evaluation-harness switches of ``satpose montecarlo`` (synthetic mode only).

    initial_estimate: "paper" — the filters start from the truth plus the paper's fixed
    initial errors (estimation.kf.*_err0, estimation.rotation.*_err0, b0_mm, the spherical
    inertia guess), the same in every seed; "drawn" — the harness draws the initial
    estimation error per seed from each filter's own P0, x̂0 = x0_true + e, e ~ N(0, P0)
    (pipeline/estimation.py ``drawn_initial_state``; the inertia ratios conditioned on a
    rigid body), the textbook NEES test (Bar-Shalom §5.4.2).  Either way only the synthetic harness reads the truth for this; rendered mode
    refuses "drawn".
    """
    initial_estimate: Literal["paper", "drawn"] = "paper"


class MetaConfig(_Model):
    """Written by satpose into a run's resolved scenario.toml; ignored on input."""
    satpose_version: str = ""
    mode: str = ""
    source: str = ""
    # rendered mode, `run --measurements DIR`: the run whose front-end output it estimated
    # from (its images were not read again); "" where the front end ran
    measurements_from: str = ""


FREE_TABLE = "frontend"   # the one table whose keys are not fixed here: any key may be set


class Scenario(_Model):
    meta: MetaConfig = MetaConfig()
    run: RunConfig
    environment: EnvironmentConfig
    orbit: OrbitConfig
    chaser: ChaserConfig = ChaserConfig()
    target: TargetConfig
    camera: CameraConfig
    synthetic: SyntheticConfig = SyntheticConfig()
    estimation: EstimationConfig
    render: RenderConfig = RenderConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    montecarlo: MonteCarloConfig = MonteCarloConfig()
    # rendered mode's front-end settings: FrontEndConfig field -> value (the pipeline's
    # front end checks the names and values, pipeline.frontend.config.front_end_config,
    # wherever a scenario is loaded to run; scenes does not import pipeline).  Empty: the
    # front end's own defaults.
    frontend: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _cross(self):
        R_e = self.environment.earth_radius_m
        for name in ("target", "chaser"):
            el = getattr(self.orbit, name)
            perigee_m = el.a_km * 1e3 * (1.0 - el.e)
            if perigee_m <= R_e:
                raise ValueError(f"orbit.{name}: the perigee a_km × (1 − e) = "
                                 f"{perigee_m / 1e3:.6g} km is inside the Earth "
                                 f"(environment.earth_radius_m = {R_e / 1e3:.6g} km); a_km is "
                                 f"the semi-major axis from the Earth's centre, not the "
                                 f"altitude (the paper's is 6700 km)")
        ids = {f.id for f in self.target.features}
        for name in ("initial_frame_ids", "reframe_ids"):
            sel = getattr(self.estimation, name)
            if sel is None:
                continue
            missing = [i for i in sel if i not in ids]
            if missing:
                raise ValueError(f"estimation.{name}: feature ids {missing} are not in "
                                 f"target.features")
            pos = self.target.feature_positions()
            a, b, c = (pos[i] for i in sel)
            if np.linalg.norm(np.cross(b - a, c - a)) < 1e-9:
                raise ValueError(f"estimation.{name}: features {list(sel)} are collinear")
        for loss in self.synthetic.feature_loss:
            if loss.id not in ids:
                raise ValueError(f"synthetic.feature_loss: id {loss.id} is not in target.features")
        return self

    def with_overrides(self, source: str = "<overrides>", **dotted) -> "Scenario":
        """Return a copy with dotted keys replaced, e.g. ``{"run.seed": 3}``; re-validated,
        a problem named as in ``source`` (where the overrides came from).

        A table value sets the keys it holds (``{"run": {"seed": 3}}`` is ``run.seed``),
        not the whole table; a plain value for a table is refused naming its keys."""
        data = self.model_dump()
        for key, value in flatten_overrides(dotted).items():
            node = data
            *head, last = key.split(".")
            if head == [FREE_TABLE]:            # its names are checked by the front end
                data[FREE_TABLE][last] = value
                continue
            for depth, part in enumerate(head):
                if not isinstance(node, dict) or part not in node:
                    raise ScenarioError(f"override {key!r}: no such key" + _near(
                        node, part, head[:depth], head[depth + 1:] + [last]))
                node = node[part]
            if not isinstance(node, dict) or last not in node:
                raise ScenarioError(f"override {key!r}: no such key" + _near(node, last, head, []))
            if isinstance(node[last], dict):
                keys = ", ".join(f"{key}.{k}" for k in list(node[last])[:3]) or f"{key}.<name>"
                raise ScenarioError(f"override {key!r}: a table of keys ({keys}, ...), not "
                                    f"one value; set one of its keys")
            node[last] = value
        return scenario_from_dict(data, source=source)


def _near(node, name: str, head: list[str], rest: list[str]) -> str:
    """"; did you mean 'a.b.c'?" with ``name`` replaced by the key of the table ``node`` (at
    dotted ``head``, ``rest`` after it) closest to it, or ""."""
    import difflib
    if not isinstance(node, dict):
        return ""
    near = difflib.get_close_matches(name, [str(k) for k in node], n=1)
    return f"; did you mean {'.'.join(head + near[:1] + rest)!r}?" if near else ""


def flatten_overrides(over: dict) -> dict:
    """Dotted key -> value of overrides whose values may be tables: ``{"run": {"seed":
    3}}`` (TOML's ``run.seed = 3`` inside a table) is ``{"run.seed": 3}``; later keys win,
    so two tables that set different keys of one section both keep theirs."""
    flat: dict = {}

    def expand(key, value):
        if isinstance(value, dict):
            for k, v in value.items():
                expand(f"{key}.{k}", v)
        else:
            flat[key] = value

    for key, value in over.items():
        expand(key, value)
    return flat


def _format_errors(err: ValidationError, source: str) -> str:
    """One line per problem, "source: key 'a.b': why"; a check across sections (no key)
    reads "source: why" and names its keys itself.  Unknown keys come first: a misspelt
    section name also makes the real one "missing", and the typo is the one to fix."""
    lines = []
    for e in sorted(err.errors(), key=lambda e: e["type"] != "extra_forbidden"):
        loc = ""
        for part in e["loc"]:
            loc += f"[{part}]" if isinstance(part, int) else (f".{part}" if loc else str(part))
        kind = e["type"]
        if kind == "extra_forbidden":
            msg = "unknown key (check the spelling against scenes/paper2014.toml)"
        elif kind == "missing":
            msg = "missing value (required)"
        else:
            msg = e["msg"].removeprefix("Value error, ")
        lines.append(f"{source}: key '{loc}': {msg}" if loc else f"{source}: {msg}")
    return "\n".join(lines)


def scenario_from_dict(data: dict, source: str = "<dict>") -> Scenario:
    """Validate a plain dict (as read from TOML) into a :class:`Scenario`."""
    try:
        # JSON mode: strict types (no "1" -> 1), arrays become tuples, ints are floats.
        return Scenario.model_validate_json(json.dumps(data))
    except ValidationError as err:
        raise ScenarioError(_format_errors(err, source)) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file.  Raises ScenarioError naming file and key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a text (UTF-8) file; pass --config PATH to a "
                            f"scenario .toml, e.g. {PAPER_SCENARIO}") from None
    except FileNotFoundError:
        raise ScenarioError(f"{path}: scenario file not found (pass --config PATH to an "
                            f"existing .toml, e.g. {PAPER_SCENARIO})") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario file: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return scenario_from_dict(data, source=str(path))


def scenario_to_dict(scn: Scenario) -> dict:
    """Plain dict for TOML output (tuples as lists, None dropped)."""
    def clean(x):
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items() if v is not None}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x
    return clean(scn.model_dump())
