"""Materials, light and the target's scene description as plain Mitsuba dicts (numpy only).

Nothing here imports Mitsuba: transforms are (4, 4) numpy arrays under ``to_world`` and
bitmaps are numpy arrays under ``bitmap``; ``pipeline/render.py`` converts them and calls
``mi.load_dict``.  World frame = ``cam`` (the left camera, OpenCV axes), so every
coordinate stays within ~15 m of the origin (float32-friendly).

Radiometry.  RGB channels carry band-integrated radiance [W/(m² sr)] (the sensor model
takes their mean as the panchromatic signal).  The sun is a directional emitter of
E_sun = 1361 W/m² arriving along -sun_cam.  Earthshine is a uniform-radiance disc of
half-angle asin(R_E / r) around the Earth's direction, of radiance
L_E = a E_sun φ / π with the Bond albedo a and the lit fraction φ = (1 - ŝ·ê)/2 of the
disc seen from the target (ŝ to the sun, ê to the Earth): Lambertian Earth, crude phase.
"""

from __future__ import annotations

import numpy as np

SOLAR_IRRADIANCE_W_M2 = 1361.0

# BSDFs by material name (Mitsuba 3 plugin dicts).
MATERIALS: dict[str, dict] = {
    # MLI: gold-coloured aluminised Kapton, a rough conductor; the wrinkles are geometry.
    "mli": {"type": "roughconductor", "material": "Au", "distribution": "ggx", "alpha": 0.18},
    # Painted panel frames: diffuse light grey (white paint, aged).
    "frame": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.62, 0.62, 0.6]}},
    # Solar cells: dark, glossy (cover glass over a blue-black cell).
    "solar_cell": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.04,
                   "int_ior": 1.5, "diffuse_reflectance": {"type": "rgb",
                                                           "value": [0.02, 0.025, 0.06]}},
    # Wing substrate (back side and the margin around the cells): white paint.
    "wing_back": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.7, 0.7]}},
    # Bare aluminium: yokes and antenna mast.
    "aluminium": {"type": "roughconductor", "material": "Al", "distribution": "ggx",
                  "alpha": 0.3},
    # Antenna dish: white diffuse paint.
    "antenna": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.8, 0.78]}},
}


def frame_with_z(d: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose third column is the unit vector ``d`` (any roll)."""
    z = np.asarray(d, float) / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def homogeneous(R: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) [R | t; 0 1]."""
    T = np.eye(4)
    T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def sun_to_world(sun_cam: np.ndarray) -> np.ndarray:
    """(4, 4) to_world of Mitsuba's directional emitter: local +z = travel = -sun_cam."""
    return homogeneous(frame_with_z(-np.asarray(sun_cam, float)))


def earth_to_world(earth_cam: np.ndarray) -> np.ndarray:
    """(4, 4) to_world of the Earthshine envmap: its local +y (the map's top row, Mitsuba's
    lat-long convention) onto ``earth_cam``."""
    e = np.asarray(earth_cam, float) / np.linalg.norm(earth_cam)
    R = frame_with_z(e)                    # columns x, y, z=e
    return homogeneous(np.column_stack([R[:, 0], e, -R[:, 1]]))   # proper: x, e, x × e


def earth_disc_map(width: int, height: int, half_angle_rad: float) -> np.ndarray:
    """(height, width, 3) float32 lat-long map: 1 inside the disc around local +y.

    Rows span polar angle θ = acos(y) from 0 (top) to π; a row cut by the disc's edge
    holds its covered fraction, so the disc's solid angle is right to O(1/height²).
    """
    edges = np.linspace(0.0, np.pi, height + 1)
    lo, hi = edges[:-1], edges[1:]
    cover = np.clip((half_angle_rad - lo) / (hi - lo), 0.0, 1.0)
    img = np.repeat(cover[:, None], width, axis=1).astype(np.float32)
    return np.repeat(img[:, :, None], 3, axis=2)


def earthshine_radiance(albedo: float, sun_cam: np.ndarray, earth_cam: np.ndarray) -> float:
    """Radiance of the Earth disc [W/(m² sr)]: L_E = a E_sun φ / π, φ = (1 - ŝ·ê) / 2."""
    phase = 0.5 * (1.0 - float(np.dot(sun_cam, earth_cam)))
    return albedo * SOLAR_IRRADIANCE_W_M2 * np.clip(phase, 0.0, 1.0) / np.pi


def earth_half_angle_rad(r_tgt_m: float, earth_radius_m: float) -> float:
    """Angular radius of the Earth seen from orbit radius ``r_tgt_m`` [rad]."""
    return float(np.arcsin(min(1.0, earth_radius_m / r_tgt_m)))


def target_shapes(material_files: dict[str, str]) -> dict:
    """Scene-dict entries of the target, one PLY per material (flat shaded, body frame;
    they stay put: ``pipeline/render.py`` moves the cameras and lights around them)."""
    return {f"target_{m}": {"type": "ply", "filename": str(path), "face_normals": True,
                            "bsdf": dict(MATERIALS[m])}
            for m, path in material_files.items()}


def earthshine_irradiance(radiance_w_m2_sr: float, half_angle_rad: float) -> float:
    """Irradiance [W/m²] on a surface facing the centre of a uniform disc of radiance L and
    angular radius α: E = π L sin²α (the directional Earthshine model)."""
    return float(np.pi * radiance_w_m2_sr * np.sin(half_angle_rad) ** 2)


def lights(earth_map: np.ndarray | None, earth_directional: bool = False) -> dict:
    """Sun (directional) and optionally Earthshine (an envmap holding ``earth_map``, or a
    directional light); directions and strengths are set per frame."""
    d = {"sun": {"type": "directional", "to_world": sun_to_world([0.0, 0.0, -1.0]),
                 "irradiance": {"type": "rgb", "value": [SOLAR_IRRADIANCE_W_M2] * 3}}}
    if earth_directional:
        d["earthshine"] = {"type": "directional", "to_world": sun_to_world([0.0, 1.0, 0.0]),
                           "irradiance": {"type": "rgb", "value": [1.0] * 3}}
    elif earth_map is not None:
        d["earthshine"] = {"type": "envmap", "bitmap": earth_map, "scale": 1.0,
                           "to_world": earth_to_world([0.0, 1.0, 0.0])}
    return d
