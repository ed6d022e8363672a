"""Test images for the front end without the renderer: a box with raised square frames.

A flat-shaded polyhedron drawn with ``cv2.fillPoly`` (painter's order, supersampled and
area-averaged for exact anti-aliasing), plus shot and read noise and quantisation.  This is
a *generator* for tests and experiments; it returns the true corner pixels beside the
images, which the front end never sees.

Geometry (body frame, metres): a cube of half size ``half_m``; on each face a raised square
frame (outer half size ``frame_half_m``, bar width ``bar_m``, standing ``height_m`` off the
face).  Corners: the top and base, outer and inner corners of every frame,
and the cube's own eight corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.rig import StereoRig

SUPERSAMPLE = 8  # fillPoly fills pixel centres up to half a (fine) pixel outside an edge:
                # every polygon grows by 0.5/8 = 0.06 px, the generator's known bias
_SHIFT = 4      # fillPoly fixed-point bits


@dataclass(frozen=True)
class BoxModel:
    half_m: float = 1.0
    frame_half_m: float = 0.75
    bar_m: float = 0.15
    height_m: float = 0.05
    albedo_face: float = 0.35
    albedo_frame: float = 0.85

    def _face_axes(self):
        """(normal, u, v) of the six faces, right-handed u x v = normal."""
        out = []
        for k in range(3):
            for s in (1.0, -1.0):
                n = np.zeros(3); n[k] = s
                u = np.zeros(3); u[(k + 1) % 3] = 1.0
                v = np.cross(n, u)
                out.append((n, u, v))
        return out

    def corners_body(self) -> np.ndarray:
        """(M, 3) model corners in body [m]; row index = corner id."""
        pts = [np.array([sx, sy, sz]) * self.half_m
               for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        a, w, h = self.frame_half_m, self.bar_m, self.height_m
        for n, u, v in self._face_axes():
            c = n * self.half_m
            for su, sv in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
                pts.append(c + n * h + (su * u + sv * v) * a)          # top outer
                pts.append(c + n * h + (su * u + sv * v) * (a - w))    # top inner
                pts.append(c + (su * u + sv * v) * a)                  # base outer
                pts.append(c + (su * u + sv * v) * (a - w))            # base inner
        return np.array(pts)

    def corner_normals_body(self) -> np.ndarray:
        """(M, 3) normal of the face each corner belongs to (cube corners: their diagonal)."""
        ns = [np.array([sx, sy, sz]) / np.sqrt(3) for sx in (-1, 1) for sy in (-1, 1)
              for sz in (-1, 1)]
        for n, _, _ in self._face_axes():
            ns += [n] * 16
        return np.array(ns)

    def polygons_body(self) -> list[tuple[int, list[tuple[np.ndarray, np.ndarray, float]]]]:
        """Per face: list of (vertices (k,3), normal (3,), albedo) in drawing order."""
        faces = []
        a, w, h = self.frame_half_m, self.bar_m, self.height_m
        b = a - w
        for n, u, v in self._face_axes():
            c = n * self.half_m
            polys = [(np.array([c + (su * u + sv * v) * self.half_m for su, sv in
                                ((1, 1), (-1, 1), (-1, -1), (1, -1))]), n, self.albedo_face)]
            sq = [(1, 1), (-1, 1), (-1, -1), (1, -1)]
            walls, tops = [], []
            for i in range(4):
                s0, s1 = np.array(sq[i], float), np.array(sq[(i + 1) % 4], float)
                o0, o1 = c + (s0[0] * u + s0[1] * v) * a, c + (s1[0] * u + s1[1] * v) * a
                i0, i1 = c + (s0[0] * u + s0[1] * v) * b, c + (s1[0] * u + s1[1] * v) * b
                mid = 0.5 * (s0 + s1)
                out_n = mid[0] * u + mid[1] * v
                walls.append((np.array([o0, o1, o1 + n * h, o0 + n * h]), out_n, self.albedo_frame))
                walls.append((np.array([i0, i1, i1 + n * h, i0 + n * h]), -out_n, self.albedo_frame))
                tops.append((np.array([o0 + n * h, o1 + n * h, i1 + n * h, i0 + n * h]), n,
                             self.albedo_frame))
            faces.append((n, polys + walls + tops))
        return faces


def render_view(model: BoxModel, rig: StereoRig, R_cam_from_body: np.ndarray,
                p_com_cam: np.ndarray, sun_cam: np.ndarray, camera: str,
                ambient: float = 0.04, gain: float = 0.9) -> np.ndarray:
    """(H, W) float32 noiseless radiance-like image in [0, 1] of the model in ``camera``."""
    W, H = rig.width, rig.height
    s = SUPERSAMPLE
    canvas = np.zeros((H * s, W * s), dtype=np.uint8)
    _, t_cam = rig.extrinsics(camera)
    c_cam = -t_cam          # this camera's centre in cam (cameras are parallel)
    sun = np.asarray(sun_cam, float) / np.linalg.norm(sun_cam)
    entries = []
    for n_body, polys in model.polygons_body():
        n = R_cam_from_body @ n_body
        centre = R_cam_from_body @ (n_body * model.half_m) + p_com_cam
        if n @ (c_cam - centre) <= 0:
            continue
        entries.append((np.linalg.norm(centre - c_cam), n, polys))
    entries.sort(key=lambda e: -e[0])
    for _, _, polys in entries:
        for verts, n_body, albedo in polys:
            V = verts @ R_cam_from_body.T + p_com_cam
            n = R_cam_from_body @ n_body
            if n @ (c_cam - V.mean(axis=0)) <= 0:
                continue
            uv, _ = rig.project(V, camera)
            hi = (uv + 0.5) * s - 0.5                      # pixel centres at integers
            pts = np.rint(hi * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
            value = float(np.clip(ambient + gain * albedo * max(0.0, float(n @ sun)), 0, 1))
            cv2.fillPoly(canvas, [pts], int(round(255 * value)), lineType=cv2.LINE_8, shift=_SHIFT)
    return cv2.resize(canvas.astype(np.float32) / 255.0, (W, H), interpolation=cv2.INTER_AREA)


def digitise(img: np.ndarray, rng: np.random.Generator, full_well_e: float = 4000.0,
             read_e: float = 5.0, bits: int = 12) -> np.ndarray:
    """(H, W) uint16 (bits <= 16) image: Poisson-like shot noise, read noise, quantisation."""
    e = img.astype(np.float64) * full_well_e
    e = e + rng.normal(size=e.shape) * np.sqrt(e + read_e**2)
    levels = (1 << bits) - 1
    dn = np.clip(np.rint(e / full_well_e * levels), 0, levels)
    return (dn * ((1 << 16) - 1) / levels).round().astype(np.uint16)


def true_corner_pixels(model: BoxModel, rig: StereoRig, R_cam_from_body: np.ndarray,
                       p_com_cam: np.ndarray) -> dict[str, np.ndarray]:
    """Truth of one frame: p_cam (M, 3) [m], uv_left/uv_right (M, 2) [px], visible (M,) bool
    (the corner's face turns toward both cameras; interior corners on the far side of a
    frame may still be hidden, which is good enough for association)."""
    P = model.corners_body() @ R_cam_from_body.T + p_com_cam
    N = model.corner_normals_body() @ R_cam_from_body.T
    uvl, zl = rig.project(P, "left")
    uvr, zr = rig.project(P, "right")
    vis = np.ones(len(P), bool)
    for cam in ("left", "right"):
        c = -rig.extrinsics(cam)[1]
        vis &= np.einsum("ij,ij->i", N, c - P) > 0
    vis &= rig.in_image(uvl, zl, 2.0) & rig.in_image(uvr, zr, 2.0)
    return {"p_cam": P, "uv_left": uvl, "uv_right": uvr, "visible": vis}
