"""Mitsuba 3 stereo rendering of the target, scene loaded once, updated per frame.

:func:`load_scene` puts Mitsuba's world at ``cam`` (left camera, OpenCV axes: x right,
y down, z optical axis).  Mitsuba's camera looks along its local +z with x left and y up,
so a camera whose OpenCV axes equal ``cam`` has to_world = R_cam_from_mitsuba =
diag(-1, -1, 1); the right camera adds the translation of its centre in cam.
:class:`TargetRenderer` instead keeps Mitsuba's world at the target's BODY frame: the
meshes are loaded once in body coordinates and never touched again; per frame the two
sensors get to_world = T_body_from_cam · camera_to_world (:func:`body_from_cam`) and the
sun and Earthshine directions are rotated into body.  The scene's bounding box (the
target's, Mitsuba leaves sensors out) then never changes and no shape is rebuilt.  float32
is fine: the cameras sit ~10 m from the body origin.

Measured (2026-12-14, this repo's 2-core CPU box shared with other jobs, llvm_ad_rgb, paper
scenario: path tracer depth 4, 16 spp sun pass + 4 spp directional Earthshine pass, frames
t = 1..5 s (1024²: 1..3 s, 2048²: 1 s) after a warm-up frame, one process, the
vertex-moving renderer and this one alternating frame by frame; set_frame + render per
stereo pair, median; process CPU seconds, then wall seconds):
  256²   CPU 1.08 -> 0.62 s   wall 1.01 -> 0.71 s
  512²   CPU 3.42 -> 2.01 s   wall 3.65 -> 2.03 s
  1024²  CPU 9.87 -> 6.48 s   wall 9.10 -> 6.49 s
  2048²  CPU 30.0 -> 23.8 s   wall 24.1 -> 12.6 s   (one pair)
set_frame 0.012-0.043 s -> 0.002-0.010 s; image mean radiance new/old within ±0.09 % in
every frame and camera.  Wall times vary up to 2x with the box's load.  Rewriting the
7120-triangle mesh itself costs no measurable render time (a fresh cam-frame load renders
as fast as a moved one); most of the gain is a per-render cost of the vertex-moving scene
with the Earthshine emitter present, whose cause was not isolated.

Mitsuba takes a field of view, not K:
with fov_axis='x', tan(fov/2) = (W/2)/f_px; its film's continuous pixel coordinates put
pixel centres at i + 1/2, so the film centre W/2 is OpenCV's (W-1)/2.

A region of interest (``render.roi_px``) is its own small film with the principal point
moved (``roi_rig``), never a film crop: changing ``film.crop_offset`` recompiles kernels.

Per frame only the sensors' to_world, the sun's direction and irradiance and the
Earthshine emitter's orientation and strength change (``mi.traverse`` + ``update()``);
film sizes stay fixed, so the JIT kernels compile once (see :func:`jit_misses` and the
test).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.rig import StereoRig
from scenes import materials
from scenes.config import RenderConfig, Scenario
from scenes.target import TargetModel, build_target

R_CAM_FROM_MITSUBA = np.diag([-1.0, -1.0, 1.0])

_mi = None
_dr = None


def mitsuba(variant: str = "llvm_ad_rgb", threads: int = 0):
    """Import Mitsuba with ``variant`` set (once per process); returns (mi, dr).

    A missing or unusable libLLVM is reported as a RuntimeError naming the fix.
    """
    global _mi, _dr
    if _mi is None:
        if variant.startswith("llvm"):
            from pipeline.llvm_check import require_llvm
            require_llvm()
        import drjit as dr
        import mitsuba as mi
        mi.set_variant(variant)
        if threads > 0:
            dr.set_thread_count(threads)
        _mi, _dr = mi, dr
    elif _mi.variant() != variant:
        _mi.set_variant(variant)
    return _mi, _dr


def camera_fov_deg(rig: StereoRig) -> float:
    """Horizontal field of view [deg]: tan(fov/2) = (W/2)/f_px."""
    return float(np.rad2deg(2.0 * np.arctan((rig.width / 2.0) / rig.focal_px)))


def camera_to_world(rig: StereoRig, camera: str) -> np.ndarray:
    """(4, 4) to_world of Mitsuba's sensor for ``camera``: [R_cam_from_mitsuba | c_cam]."""
    R, t = rig.extrinsics(camera)          # x_camera = R x_cam + t
    c_cam = -R.T @ t                       # camera centre in cam [m]
    return materials.homogeneous(R.T @ R_CAM_FROM_MITSUBA, c_cam)


def body_from_cam(R_cam_from_body: np.ndarray, p_com_cam: np.ndarray) -> np.ndarray:
    """(4, 4) T_body_from_cam = [R_cam_from_bodyᵀ | -R_cam_from_bodyᵀ p_com_cam]
    (x_body = R_cam_from_bodyᵀ (x_cam - p_com_cam), metres)."""
    R = np.asarray(R_cam_from_body, float)
    return materials.homogeneous(R.T, -R.T @ np.asarray(p_com_cam, float))


def sensor_dict(rig: StereoRig, camera: str, spp: int, mono: bool = False,
                world_from_cam: np.ndarray | None = None,
                sampler: str = "independent") -> dict:
    """Mitsuba perspective sensor of one camera of the rig (box filter = pixel area);
    ``world_from_cam`` (4, 4) places cam in Mitsuba's world (None: world = cam).

    The principal point (cx, cy) may sit anywhere (a region of interest is a small film
    whose K has a shifted principal point): Mitsuba's ``principal_point_offset_x`` moves
    the image by -offset·W pixels, so offset = -(cx + 1/2 - W/2) / W (same for y).
    """
    if abs(rig.K[0, 0] - rig.K[1, 1]) > 1e-9 * rig.K[0, 0]:
        raise ValueError("the renderer supports square pixels only (fx == fy)")
    cx, cy = rig.K[0, 2], rig.K[1, 2]
    return {"type": "perspective", "fov": camera_fov_deg(rig), "fov_axis": "x",
            "principal_point_offset_x": -(cx + 0.5 - rig.width / 2.0) / rig.width,
            "principal_point_offset_y": -(cy + 0.5 - rig.height / 2.0) / rig.height,
            "near_clip": 0.05, "far_clip": 1000.0,
            "to_world": (camera_to_world(rig, camera) if world_from_cam is None
                         else world_from_cam @ camera_to_world(rig, camera)),
            "film": {"type": "hdrfilm", "width": rig.width, "height": rig.height,
                     "rfilter": {"type": "box"},
                     "pixel_format": "luminance" if mono else "rgb"},
            "sampler": {"type": sampler, "sample_count": spp}}


def roi_rig(rig: StereoRig, roi_px: tuple[int, int, int, int] | None) -> StereoRig:
    """The rig seen through a region of interest (x0, y0, width, height) [px] of ``rig``'s
    pixel grid: same cameras, film of the ROI's size, principal point shifted by (-x0, -y0).
    Pixel (u, v) of the ROI image is pixel (u + x0, v + y0) of the full image."""
    if roi_px is None:
        return rig
    x0, y0, w, h = roi_px
    if x0 + w > rig.width or y0 + h > rig.height:
        raise ValueError(f"render.roi_px {list(roi_px)} reaches outside the "
                         f"{rig.width}x{rig.height} image")
    K = rig.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return StereoRig(K=K, width=int(w), height=int(h), R_cam_from_chs=rig.R_cam_from_chs,
                     c_left_chs=rig.c_left_chs, c_right_chs=rig.c_right_chs)


def render_rig(scn: Scenario) -> StereoRig:
    """The rig the renderer films: camera at ``render.resolution_px``, then ``roi_px``."""
    return roi_rig(StereoRig.from_config(scn.camera, scn.render.resolution_px),
                   scn.render.roi_px)


def _to_mitsuba(mi, node):
    """Convert numpy transforms/bitmaps of a scenes/ dict into Mitsuba objects."""
    if isinstance(node, dict):
        out = {}
        for k, v in node.items():
            if k == "to_world" and isinstance(v, np.ndarray):
                out[k] = mi.ScalarTransform4f(v.astype(np.float64))
            elif k == "bitmap" and isinstance(v, np.ndarray):
                out[k] = mi.Bitmap(np.ascontiguousarray(v, dtype=np.float32))
            else:
                out[k] = _to_mitsuba(mi, v)
        return out
    return node


def load_scene(content: dict, rig: StereoRig, cfg: RenderConfig,
               world_from_cam: np.ndarray | None = None):
    """mi.Scene of ``content`` (shapes, emitters from scenes/) seen by both cameras.

    Sensors are ``left`` (index 0) and ``right`` (index 1); ``world_from_cam`` (4, 4) is
    the pose of cam in the world ``content`` is written in (None: world = cam), e.g.
    :func:`body_from_cam` for a body-frame scene.
    """
    mi, _ = mitsuba(cfg.variant, cfg.threads)
    scene = {"type": "scene",
             "integrator": ({"type": "path", "max_depth": cfg.max_depth}
                            if cfg.integrator == "path" else {"type": "direct"}),
             "left": sensor_dict(rig, "left", cfg.spp, "mono" in cfg.variant,
                                 world_from_cam, cfg.sampler),
             "right": sensor_dict(rig, "right", cfg.spp, "mono" in cfg.variant,
                                  world_from_cam, cfg.sampler)}
    scene.update(content)
    return mi.load_dict(_to_mitsuba(mi, scene))


def render_pair(scene, seed: int, spp: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Left and right radiance images, (H, W, C) float32 [W/(m² sr)] of a scene built by
    :func:`load_scene` (or a :class:`CamFrameScene`); ``spp`` None uses the sensors'
    sample count."""
    mi = _mi
    scene = getattr(scene, "mi_scene", scene)
    out = []
    for k in range(2):
        img = mi.render(scene, sensor=k, seed=(2 * seed + k) % 2**32, spp=spp or 0)
        out.append(np.array(img, dtype=np.float32))
    return out[0], out[1]


def jit_misses(dr) -> int:
    """Kernels not found in drjit's in-memory cache since the last call (compiled, or
    loaded from its on-disk cache) — each costs code generation; clears the history.

    Needs ``dr.set_flag(dr.JitFlag.KernelHistory, True)``.
    """
    return sum(1 for e in dr.kernel_history()
               if e.get("cache_hit") is not None
               and (not e["cache_hit"] or e.get("cache_disk", 0)))


class CamFrameScene:
    """A body-frame mi.Scene seen from ``cam``: ``ray_intersect`` / ``ray_test`` take rays
    in cam [m] and move them into body with the current frame's pose; the hit distance
    ``t`` [m] is frame-free, while ``p``, ``n`` and the other vectors of the returned
    interaction are in BODY.  Everything else is the wrapped scene's (``mi_scene``)."""

    def __init__(self, mi, mi_scene):
        self._mi = mi
        self.mi_scene = mi_scene
        self.T_body_from_cam = np.eye(4)

    def _to_body(self, ray_cam):
        return self._mi.Transform4f(self.T_body_from_cam.astype(np.float32)) @ ray_cam

    def ray_intersect(self, ray_cam, *args, **kwargs):
        return self.mi_scene.ray_intersect(self._to_body(ray_cam), *args, **kwargs)

    def ray_test(self, ray_cam, *args, **kwargs):
        return self.mi_scene.ray_test(self._to_body(ray_cam), *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.mi_scene, name)


@dataclass(frozen=True)
class FrameLight:
    """Lighting of one frame: unit vectors in cam, eclipse flag, Earthshine radiance."""
    sun_cam: np.ndarray
    earth_cam: np.ndarray
    eclipse: bool
    earthshine_w_m2_sr: float


class TargetRenderer:
    """The paper target in a stereo scene: load once, then :meth:`set_frame` + render.

    Truth flows in here (the renderer is the world): target pose and lighting.  Mitsuba's
    world is the body frame (static meshes); :meth:`set_frame` moves the cameras and
    lights.  ``scene`` is a :class:`CamFrameScene` (rays in cam); ``scene.mi_scene`` the
    body-frame mi.Scene.
    """

    def __init__(self, scn: Scenario, model: TargetModel | None = None,
                 work_dir: str | Path | None = None):
        self.scn = scn
        self.cfg = scn.render
        self.rig = render_rig(scn)
        self.model = model or build_target(scn.target.model, scn.target.features)
        self._tmp = None
        if work_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="satpose_model_")
            work_dir = self._tmp.name
        files = self.model.export_materials(work_dir)      # PLYs in body coordinates
        content = materials.target_shapes(files)
        self.earthshine = scn.environment.earthshine
        earth_map = None
        self.earth_directional = self.earthshine and self.cfg.earthshine_model == "directional"
        if self.earthshine and not self.earth_directional:
            w, h = self.cfg.earthshine_map_px
            earth_map = materials.earth_disc_map(w, h, self._earth_half_angle())
        content.update(materials.lights(earth_map, self.earth_directional))
        mi_scene = load_scene(content, self.rig, self.cfg)
        self.mi, self.dr = mitsuba(self.cfg.variant, self.cfg.threads)
        self.scene = CamFrameScene(self.mi, mi_scene)
        self.params = self.mi.traverse(mi_scene)
        self._sun_strength = materials.SOLAR_IRRADIANCE_W_M2
        self._earth_strength = 0.0
        self._earth_spp = self.cfg.earthshine_pass_spp

    def _earth_half_angle(self) -> float:
        a = self.scn.orbit.target.a_km * 1e3 * (1.0 - self.scn.orbit.target.e)
        return materials.earth_half_angle_rad(a, self.scn.environment.earth_radius_m)

    def light_for(self, sun_cam, earth_cam, eclipse: bool) -> FrameLight:
        L = (materials.earthshine_radiance(self.scn.environment.earth_albedo, sun_cam,
                                           earth_cam) if self.earthshine else 0.0)
        return FrameLight(np.asarray(sun_cam, float), np.asarray(earth_cam, float),
                          bool(eclipse), float(L))

    def set_frame(self, R_cam_from_body: np.ndarray, p_com_cam: np.ndarray,
                  light: FrameLight) -> None:
        """Put the target at [R_cam_from_body | p_com_cam] and set the lights: the body
        frame stays Mitsuba's world; the sensors move to T_body_from_cam · camera_to_world
        and the sun / Earth unit vectors are rotated into body (x_body = Rᵀ x_cam)."""
        mi, p = self.mi, self.params
        R = np.asarray(R_cam_from_body, float)
        T = body_from_cam(R, p_com_cam)
        self.scene.T_body_from_cam = T
        for cam in ("left", "right"):
            p[f"{cam}.to_world"] = mi.AffineTransform4f(T @ camera_to_world(self.rig, cam))
        sun_body, earth_body = R.T @ light.sun_cam, R.T @ light.earth_cam
        p["sun.to_world"] = mi.AffineTransform4f(materials.sun_to_world(sun_body))
        self._sun_strength = 0.0 if light.eclipse else materials.SOLAR_IRRADIANCE_W_M2
        if self.earth_directional:      # light travels from the Earth: along -earth
            p["earthshine.to_world"] = mi.AffineTransform4f(
                materials.sun_to_world(earth_body))
            self._earth_strength = materials.earthshine_irradiance(
                light.earthshine_w_m2_sr, self._earth_half_angle())
        elif self.earthshine:           # the disc map is symmetric about its axis: any roll
            p["earthshine.to_world"] = mi.AffineTransform4f(
                materials.earth_to_world(earth_body))
            self._earth_strength = light.earthshine_w_m2_sr
        else:
            self._earth_strength = 0.0
        self._set_emitters(sun=True, earth=True)

    def render(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) radiance, (H, W, C) float32 [W/(m² sr)].

        Mitsuba's path tracer picks one emitter at random per light sample, which with the
        sun and the Earth both on turns into binary noise at low spp.  With Earthshine on,
        the sun and the Earth are therefore rendered as two passes, each with the other
        emitter switched off (zero strength and zero sampling weight), and added: light
        transport is linear in the emitters, so the sum is the full image.  The Earth pass
        uses ``render.earthshine_spp`` samples (default spp/4, at least 1).
        """
        if not self.earthshine or self._earth_strength == 0.0 or self._sun_strength == 0.0:
            # one emitter at most: a single pass (in eclipse only the Earth, at full spp)
            only_earth = self.earthshine and self._sun_strength == 0.0
            self._set_emitters(sun=not only_earth, earth=only_earth)
            out = render_pair(self.scene, seed, spp=self.cfg.spp)
        else:
            self._set_emitters(sun=True, earth=False)
            sun = render_pair(self.scene, seed, spp=self.cfg.spp)
            self._set_emitters(sun=False, earth=True)
            earth = render_pair(self.scene, seed + 2**30, spp=self._earth_spp)
            out = (sun[0] + earth[0], sun[1] + earth[1])
        self._set_emitters(sun=True, earth=True)
        return out

    def _set_emitters(self, sun: bool, earth: bool) -> None:
        mi, dr, p = self.mi, self.dr, self.params
        col = mi.Color3f if "rgb" in mi.variant() else mi.Float
        p["sun.irradiance.value"] = dr.opaque(col, self._sun_strength if sun else 0.0)
        p["sun.sampling_weight"] = 1.0 if sun else 0.0
        if self.earthshine:
            key = "earthshine.irradiance.value" if self.earth_directional else "earthshine.scale"
            val = self._earth_strength if earth else 0.0
            p[key] = dr.opaque(col if self.earth_directional else mi.Float, val)
            p["earthshine.sampling_weight"] = 1.0 if earth else 0.0
        p.update()
