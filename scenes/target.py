"""The target satellite as a trimesh model, built by code in its body frame.

Body frame = the frame of Table 2 and eq. (51): origin at the centre of mass, metres.
The bus is a box of MLI blanket (crinkled, gold) carrying raised panel frames on all six
faces.  The frame on the -y face is laid out from the Table 2 points: its outer rectangle
has them as corners (ids 1-4) and its cross bars meet the rectangle at the T-junctions
(ids 5, 6), all on the frame's top plane y = -(bus_y/2 + frame_height) = -1.0 m.  The other
faces carry an inset frame with a cross, so at least three corners look at any viewing
direction.  Labelled corners: the frames' outer corners, T-junctions (where a cross bar's
centre line meets the outer edge) and crossings, the inner corners of every window
between the bars, the bus's eight vertices and the wing substrates' corners.  Two solar wings (cell grid on the -y side, frame = the substrate margin) stand
off the ±x faces on yokes, and a dish antenna on a mast sits on the +z face.

:func:`build_target` returns the parts (mesh + material name) and the corner list.  The
corners with their ids are ground truth for labels and evaluation only — never an input
of the estimators or the front end in rendered mode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from scenes.config import Feature, TargetModelConfig

# Corners that are not Table 2 points are numbered from here on.
FIRST_EXTRA_ID = 101
_TOL_M = 1e-9
_EMBED_M = 0.01       # frame bars reach this far below the wall, through the MLI wrinkles


@dataclass(frozen=True)
class Part:
    """One rigid piece of the model.

    mesh : trimesh.Trimesh — vertices in body [m]
    material : str — key of ``scenes.materials.MATERIALS``
    closed : bool — the mesh must be watertight (every piece is a closed solid)
    """
    name: str
    material: str
    mesh: trimesh.Trimesh
    closed: bool = True


@dataclass(frozen=True)
class Corner:
    """A geometric corner of the model (ground truth for labels only).

    position_body : (3,) [m]; normals_body : (K, 3) unit outward normals of the faces that
    meet there (the corner can be seen when one of them faces the viewer).
    """
    id: int
    position_body: np.ndarray
    normals_body: np.ndarray
    kind: str = "corner"  # "corner", "t_junction", "cross", "window", "bus_vertex", "wing"


@dataclass(frozen=True)
class TargetModel:
    parts: tuple[Part, ...]
    corner_list: tuple[Corner, ...] = field(default=())

    def corners(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """[(id, position_body (3,) [m], normals_body (K, 3))] for labels/evaluation."""
        return [(c.id, c.position_body.copy(), c.normals_body.copy()) for c in self.corner_list]

    def combined(self) -> trimesh.Trimesh:
        """All parts in one mesh (body frame), e.g. for ray casting."""
        return trimesh.util.concatenate([p.mesh for p in self.parts])

    def export(self, path: str | Path) -> None:
        """Write the combined mesh (.ply or .obj, by suffix) for inspection."""
        self.combined().export(str(path))

    def by_material(self) -> dict[str, trimesh.Trimesh]:
        """Material name -> all parts of that material in one mesh (body frame).

        Mitsuba merges meshes that share a BSDF into one shape, so the renderer loads one
        mesh per material and keeps its name.
        """
        groups: dict[str, list[trimesh.Trimesh]] = {}
        for p in self.parts:
            groups.setdefault(p.material, []).append(p.mesh)
        return {m: trimesh.util.concatenate(g) for m, g in groups.items()}

    def export_materials(self, directory: str | Path) -> dict[str, Path]:
        """One binary .ply per material, without vertex normals (flat shading)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        out = {}
        for m, mesh in self.by_material().items():
            path = directory / f"{m}.ply"
            path.write_bytes(trimesh.exchange.ply.export_ply(mesh, vertex_normal=False))
            out[m] = path
        return out


# --- primitives -------------------------------------------------------------------------
def _slab(lo: np.ndarray, hi: np.ndarray) -> trimesh.Trimesh:
    """Axis-aligned box between corners lo and hi (3,) [m]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    box = trimesh.creation.box(extents=hi - lo)
    box.apply_translation((lo + hi) / 2.0)
    return box


def _crinkled_box(size: np.ndarray, amplitude: float, subdivisions: int) -> trimesh.Trimesh:
    """Closed box of MLI blanket whose faces wrinkle by up to ``amplitude`` [m].

    The wrinkles are a deterministic sum of sines, windowed to vanish on the box's edges,
    so the box's vertices and edges (which are labelled corners) stay exact.
    """
    half = np.asarray(size, float) / 2.0
    mesh = trimesh.creation.box(extents=2.0 * half)
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    V = mesh.vertices.copy()
    on = np.isclose(np.abs(V), half, rtol=0.0, atol=1e-9)
    for axis in range(3):
        sel = on[:, axis] & (on.sum(axis=1) == 1)
        u, v = (V[sel][:, k] / half[k] for k in range(3) if k != axis)
        window = (1.0 - u**2) * (1.0 - v**2)
        phase = 1.7 * axis
        wrinkle = (0.5 * np.sin(9.0 * u + 3.1 * v + phase) + 0.3 * np.sin(17.0 * v - 5.0 * u)
                   + 0.2 * np.sin(29.0 * u + 23.0 * v + 2.0 * phase))
        V[sel, axis] += np.sign(V[sel, axis]) * amplitude * window * wrinkle
    return trimesh.Trimesh(V, mesh.faces, process=False)


def _dish(radius: float, depth: float, thickness: float, z0: float) -> trimesh.Trimesh:
    """Closed paraboloid dish shell around body +z, vertex at height z0 [m], opening +z."""
    r = np.linspace(0.0, radius, 17)
    z = z0 + depth * (r / radius) ** 2
    outer = np.column_stack([r, z - thickness])
    inner = np.column_stack([r[::-1], z[::-1]])
    profile = np.vstack([outer, inner])
    return trimesh.creation.revolve(profile, sections=48)


# --- panel frames -----------------------------------------------------------------------
@dataclass
class _Face:
    axis: int          # 0, 1, 2: the face normal's axis
    sign: float        # +1 or -1
    half: np.ndarray   # (3,) bus half extent

    @property
    def uv_axes(self) -> tuple[int, int]:
        return tuple(k for k in range(3) if k != self.axis)

    @property
    def normal(self) -> np.ndarray:
        n = np.zeros(3)
        n[self.axis] = self.sign
        return n

    def point(self, u: float, v: float, height: float) -> np.ndarray:
        """(3,) body point at in-plane (u, v) and ``height`` above the wall [m]."""
        p = np.zeros(3)
        a, b = self.uv_axes
        p[a], p[b] = u, v
        p[self.axis] = self.sign * (self.half[self.axis] + height)
        return p

    def bar(self, u0: float, u1: float, v0: float, v1: float, h: float) -> trimesh.Trimesh:
        lo, hi = self.point(u0, v0, -_EMBED_M), self.point(u1, v1, h)
        return _slab(np.minimum(lo, hi), np.maximum(lo, hi))


def _frame_on_face(face: _Face, rect: tuple[float, float, float, float],
                   cross_u: list[float], cross_v: list[float], w: float, h: float):
    """Bars of a rectangular frame plus cross bars, and its corners.

    rect = (u0, u1, v0, v1): outer edges of the frame [m]; cross_u: u of bars running
    along v; cross_v: v of bars running along u.  Returns (bars, corners) with corners as
    (position (3,), normals (K, 3), kind) on the frame's top plane.
    """
    u0, u1, v0, v1 = rect
    a, b = face.uv_axes
    e_u, e_v = np.eye(3)[a], np.eye(3)[b]
    n = face.normal
    bars = [face.bar(u0, u1, v0, v0 + w, h), face.bar(u0, u1, v1 - w, v1, h),
            face.bar(u0, u0 + w, v0, v1, h), face.bar(u1 - w, u1, v0, v1, h)]
    bars += [face.bar(c - w / 2, c + w / 2, v0, v1, h) for c in cross_u]
    bars += [face.bar(u0, u1, c - w / 2, c + w / 2, h) for c in cross_v]
    corners = []
    for uu, su in ((u0, -1.0), (u1, 1.0)):
        for vv, sv in ((v0, -1.0), (v1, 1.0)):
            corners.append((face.point(uu, vv, h), np.array([n, su * e_u, sv * e_v]),
                            "corner"))
    for c in cross_u:        # T-junctions where a bar along v meets the edges v0 and v1
        corners += [(face.point(c, v0, h), np.array([n, -e_v]), "t_junction"),
                    (face.point(c, v1, h), np.array([n, e_v]), "t_junction")]
    for c in cross_v:
        corners += [(face.point(u0, c, h), np.array([n, -e_u]), "t_junction"),
                    (face.point(u1, c, h), np.array([n, e_u]), "t_junction")]
    for cu in cross_u:
        for cv in cross_v:
            corners.append((face.point(cu, cv, h), n[None, :], "cross"))
    # inner corners of every window between the bars (where a corner detector fires)
    for ua, ub in _windows(u0, u1, cross_u, w):
        for va, vb in _windows(v0, v1, cross_v, w):
            for uu, su in ((ua, 1.0), (ub, -1.0)):
                for vv, sv in ((va, 1.0), (vb, -1.0)):
                    corners.append((face.point(uu, vv, h),
                                    np.array([n, su * e_u, sv * e_v]), "window"))
    return bars, corners


def _windows(lo: float, hi: float, cross: list[float], w: float) -> list[tuple[float, float]]:
    """Open intervals between the bars along one axis: outer bars of width w inside
    [lo, hi], cross bars of width w centred on ``cross``."""
    edges = [lo + w] + [x for c in sorted(cross) for x in (c - w / 2, c + w / 2)] + [hi - w]
    return [(edges[i], edges[i + 1]) for i in range(0, len(edges), 2)]


def _feature_face_layout(features: tuple[Feature, ...], face: _Face, h: float):
    """Frame rectangle and cross bars on ``face`` that put every feature on a corner or
    T-junction; raises ValueError naming the feature that cannot be placed."""
    a, b = face.uv_axes
    P = np.array([f.position_m for f in features])
    plane = face.sign * (face.half[face.axis] + h)
    off = np.abs(P[:, face.axis] - plane)
    if off.max() > 1e-6:
        bad = features[int(off.argmax())]
        raise ValueError(f"target.features id {bad.id} is not on the frame plane "
                         f"{'xyz'[face.axis]} = {plane:.4f} m of the bus (bus_size_m / 2 + "
                         f"frame_height_m); adjust target.model")
    u0, u1 = P[:, a].min(), P[:, a].max()
    v0, v1 = P[:, b].min(), P[:, b].max()
    cross_u, cross_v = set(), set()
    for f, p in zip(features, P):
        u, v = p[a], p[b]
        at_u = min(abs(u - u0), abs(u - u1)) < 1e-9
        at_v = min(abs(v - v0), abs(v - v1)) < 1e-9
        if at_u and at_v:
            continue
        if at_v:
            cross_u.add(round(float(u), 9))
        elif at_u:
            cross_v.add(round(float(v), 9))
        else:
            raise ValueError(f"target.features id {f.id} is neither a corner nor on an edge "
                             f"of the feature rectangle, so no frame corner can carry it")
    return (u0, u1, v0, v1), sorted(cross_u), sorted(cross_v)


# --- the model --------------------------------------------------------------------------
def build_target(cfg: TargetModelConfig, features: tuple[Feature, ...]) -> TargetModel:
    """Build the satellite from its parameters; Table 2 ``features`` fix the -y frame."""
    half = np.asarray(cfg.bus_size_m, float) / 2.0
    w, h = cfg.frame_width_m, cfg.frame_height_m
    parts: list[Part] = [Part("bus_mli", "mli",
                              _crinkled_box(2.0 * half, cfg.mli_crinkle_m, cfg.mli_grid))]
    raw_corners: list[tuple[np.ndarray, np.ndarray, str]] = []
    bars: list[trimesh.Trimesh] = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            face = _Face(axis, sign, half)
            a, b = face.uv_axes
            if axis == 1 and sign < 0:
                rect, cu, cv = _feature_face_layout(features, face, h)
                if not (rect[0] > -half[a] and rect[1] < half[a] and rect[2] > -half[b]
                        and rect[3] < half[b]):
                    raise ValueError("target.features do not fit on the bus's -y face; "
                                     "enlarge target.model.bus_size_m")
            else:
                m = cfg.frame_margin_m
                rect = (-half[a] + m, half[a] - m, -half[b] + m, half[b] - m)
                cu, cv = [0.0], [0.0]
            fb, fc = _frame_on_face(face, rect, cu, cv, w, h)
            bars += fb
            raw_corners += fc
    parts.append(Part("frames", "frame", trimesh.util.concatenate(bars)))
    eye = np.eye(3)
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            for sz in (-1.0, 1.0):
                raw_corners.append((half * [sx, sy, sz],
                                    np.array([sx * eye[0], sy * eye[1], sz * eye[2]]),
                                    "bus_vertex"))

    if cfg.solar_wings:
        t = cfg.wing_thickness_m
        substrate, cells, yokes = [], [], []
        nu, nv = cfg.wing_cells
        for sx in (-1.0, 1.0):
            x_in, x_out = half[0] + cfg.wing_gap_m, half[0] + cfg.wing_gap_m + cfg.wing_span_m
            lo = np.array([min(sx * x_in, sx * x_out), -t / 2, -cfg.wing_chord_m / 2])
            hi = np.array([max(sx * x_in, sx * x_out), t / 2, cfg.wing_chord_m / 2])
            substrate.append(_slab(lo, hi))
            yokes.append(_slab([min(sx * (half[0] - _EMBED_M), sx * x_in), -0.03, -0.03],
                               [max(sx * (half[0] - _EMBED_M), sx * x_in), 0.03, 0.03]))
            # cell grid on the -y side: the substrate shows as a frame around and between
            margin, gap, ct = 0.04, 0.012, 0.004
            cu = (hi[0] - lo[0] - 2 * margin) / nu
            cw = (hi[2] - lo[2] - 2 * margin) / nv
            for i in range(nu):
                for j in range(nv):
                    c_lo = [lo[0] + margin + i * cu + gap / 2, -t / 2 - ct,
                            lo[2] + margin + j * cw + gap / 2]
                    c_hi = [lo[0] + margin + (i + 1) * cu - gap / 2, -t / 2 + 1e-3,
                            lo[2] + margin + (j + 1) * cw - gap / 2]
                    cells.append(_slab(c_lo, c_hi))
            for cx in (lo[0], hi[0]):
                for cy in (lo[1], hi[1]):
                    for cz in (lo[2], hi[2]):
                        s = [1.0 if c == top else -1.0 for c, top in zip((cx, cy, cz), hi)]
                        raw_corners.append((np.array([cx, cy, cz]), eye * np.array(s)[:, None],
                                            "wing"))
        parts += [Part("wing_substrate", "wing_back", trimesh.util.concatenate(substrate)),
                  Part("solar_cells", "solar_cell", trimesh.util.concatenate(cells)),
                  Part("yokes", "aluminium", trimesh.util.concatenate(yokes))]

    if cfg.antenna:
        mast = trimesh.creation.cylinder(radius=0.03, height=cfg.antenna_mast_m + _EMBED_M,
                                         sections=16)
        mast.apply_translation([0, 0, half[2] - _EMBED_M + (cfg.antenna_mast_m + _EMBED_M) / 2])
        R = cfg.antenna_diameter_m / 2.0
        dish = _dish(R, depth=0.25 * R, thickness=0.015, z0=half[2] + cfg.antenna_mast_m)
        parts += [Part("antenna_mast", "aluminium", mast),
                  Part("antenna_dish", "antenna", dish)]

    corners = _assign_ids(raw_corners, features)
    return TargetModel(parts=tuple(parts), corner_list=tuple(corners))


def _assign_ids(raw: list[tuple[np.ndarray, np.ndarray, str]],
                features: tuple[Feature, ...]) -> list[Corner]:
    """Table 2 ids for the corners at feature points, FIRST_EXTRA_ID.. for the rest."""
    feat = {f.id: np.asarray(f.position_m, float) for f in features}
    out: list[Corner] = []
    used: set[int] = set()
    next_id = FIRST_EXTRA_ID
    for pos, normals, kind in raw:
        match = [i for i, p in feat.items() if np.linalg.norm(p - pos) < 1e-9]
        if match:
            cid = match[0]
            if cid in used:
                continue
        else:
            cid = next_id
            next_id += 1
        used.add(cid)
        out.append(Corner(cid, np.asarray(pos, float), np.asarray(normals, float), kind))
    missing = set(feat) - used
    if missing:
        raise ValueError(f"target.features ids {sorted(missing)} are not corners of the model")
    return sorted(out, key=lambda c: c.id)
