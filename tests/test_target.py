"""The trimesh target model: Table 2 corners exact, closed parts, corners seen from anywhere."""

import numpy as np
import pytest
import trimesh

from scenes.config import PAPER_SCENARIO, load_scenario
from scenes.target import FIRST_EXTRA_ID, build_target

SCN = load_scenario(PAPER_SCENARIO)
MODEL = build_target(SCN.target.model, SCN.target.features)


def test_table2_points_are_model_corners_exactly():
    corners = {i: p for i, p, _ in MODEL.corners()}
    for f in SCN.target.features:
        # Table 2 (paper section 6), body frame [m]
        np.testing.assert_allclose(corners[f.id], f.position_m, rtol=0.0, atol=1e-12)
    extra = [i for i in corners if i not in {f.id for f in SCN.target.features}]
    assert min(extra) == FIRST_EXTRA_ID and len(set(corners)) == len(corners)


def test_table2_face_frame_top_is_the_minus_y_plane():
    # the -y face's frame top must be the plane y = -1.0 m of Table 2
    cfg = SCN.target.model
    assert abs(cfg.bus_size_m[1] / 2 + cfg.frame_height_m - 1.0) < 1e-12
    frames = next(p for p in MODEL.parts if p.name == "frames").mesh
    assert abs(frames.bounds[0, 1] - (-1.0)) < 1e-12


@pytest.mark.parametrize("part", [p.name for p in MODEL.parts])
def test_closed_parts_are_watertight(part):
    p = next(q for q in MODEL.parts if q.name == part)
    assert p.closed and p.mesh.is_watertight, part
    assert p.mesh.volume > 0.0


def test_every_part_has_a_known_material():
    from scenes.materials import MATERIALS
    assert {p.material for p in MODEL.parts} <= set(MATERIALS)
    assert {"mli", "solar_cell", "frame"} <= {p.material for p in MODEL.parts}


def test_bus_fits_the_field_of_view():
    # 2048 px * 3.2 um / 25 mm at 9.4 m: ~2.46 m wide; the bus (not the wings) must fit
    fov_m = 2048 * 3.2e-6 / 25e-3 * 9.4
    assert max(SCN.target.model.bus_size_m[0], SCN.target.model.bus_size_m[2]) < fov_m - 0.5


def test_at_least_three_corners_visible_from_any_direction():
    mesh = MODEL.combined()
    ids, P, normals = zip(*MODEL.corners())
    P = np.array(P)
    n = 100                                   # Fibonacci sphere of viewing directions
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    dirs = np.column_stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z])
    worst = 1000
    for d in dirs:
        C = 10.0 * d
        to_c = C - P
        to_c /= np.linalg.norm(to_c, axis=1, keepdims=True)
        facing = np.array([(nn @ v).max() > 1e-9 for nn, v in zip(normals, to_c)])
        free = ~mesh.ray.intersects_any(P + 2e-3 * to_c, to_c)
        worst = min(worst, int((facing & free).sum()))
    assert worst >= 3, worst


def test_export_round_trip(tmp_path):
    for suffix in (".ply", ".obj"):
        path = tmp_path / f"target{suffix}"
        MODEL.export(path)
        back = trimesh.load(path, force="mesh", process=False)
        assert abs(back.bounds - MODEL.combined().bounds).max() < 1e-6


def test_features_off_the_frame_plane_are_rejected():
    bad = SCN.with_overrides(**{"target.model": {**SCN.target.model.model_dump(),
                                                 "bus_size_m": [1.6, 1.8, 1.6]}})
    with pytest.raises(ValueError, match="frame plane"):
        build_target(bad.target.model, bad.target.features)
