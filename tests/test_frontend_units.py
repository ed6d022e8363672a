"""Front end building blocks: detection accuracy and pixel convention, noise model,
rectification, stereo matching, Kabsch/RANSAC."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.frontend.config import FrontEndConfig
from pipeline.frontend.detect import (detect_corners, edge_image, edge_junction, glint_mask,
                                      noise_model, refine_corners, to_gray)
from pipeline.frontend.rigid_map import RigidMap, kabsch
from pipeline.frontend.stereo import Rectifier, epipolar_offset, match_stereo
from pipeline.frontend.synthetic_images import (BoxModel, digitise, render_view,
                                                true_corner_pixels)
from pipeline.rig import StereoRig
from scenes.config import PAPER_SCENARIO, load_scenario

MODEL = BoxModel(half_m=0.5, frame_half_m=0.38, bar_m=0.08, height_m=0.08)
R_VIEW = Rotation.from_rotvec([0.5, 0.3, 0.1]).as_matrix() @ np.array(
    [[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
P_VIEW = np.array([0.25, 0.0, 9.9])
SUN = np.array([-0.5, -0.4, -0.8])


@pytest.fixture(scope="module")
def rig():
    return StereoRig.from_config(load_scenario(PAPER_SCENARIO).camera, resolution_px=(512, 512))


@pytest.fixture(scope="module")
def pair(rig):
    rng = np.random.default_rng(7)
    L = digitise(render_view(MODEL, rig, R_VIEW, P_VIEW, SUN, "left"), rng)
    R = digitise(render_view(MODEL, rig, R_VIEW, P_VIEW, SUN, "right"), rng)
    return to_gray(L), to_gray(R), true_corner_pixels(MODEL, rig, R_VIEW, P_VIEW)


def _nearest(uv, ref):
    d = np.linalg.norm(uv[:, None, :] - ref[None, :, :], axis=2)
    return d.argmin(axis=1), d.min(axis=1)


def test_detection_hits_model_corners_with_pixel_centres_at_integers(pair):
    gl, _, T = pair
    c = detect_corners(gl, FrontEndConfig())
    vis = np.flatnonzero(T["visible"])
    j, d = _nearest(c.uv, T["uv_left"][vis])
    hit = d < 1.5
    assert hit.sum() >= 12
    err = c.uv[hit] - T["uv_left"][vis[j[hit]]]
    # A half-pixel convention slip would show as a common 0.5 px offset.
    assert np.all(np.abs(err.mean(axis=0)) < 0.15)
    assert np.median(np.linalg.norm(err, axis=1)) < 0.4
    # The stated sigma covers the error (2-D: E|e|²/σ² = 2 when calibrated).
    z2 = np.sum(err**2, axis=1) / c.sigma_px[hit] ** 2
    assert 0.3 < z2.mean() < 4.0


def test_noise_model_recovers_injected_noise():
    rng = np.random.default_rng(3)
    img = np.full((256, 256), 0.5, np.float32)
    img[:, 128:] = 0.2
    sigma = 0.01
    noisy = (img + rng.normal(0, sigma, img.shape)).astype(np.float32)
    a, b = noise_model(noisy)
    for level in (0.2, 0.5):
        assert np.sqrt(a + b * level) == pytest.approx(sigma, rel=0.15)


def test_rectifier_of_parallel_rig_and_disparity_window(rig):
    rect = Rectifier.from_camera_json(rig.to_json())
    uv = np.array([[10.0, 20.0], [300.5, 400.25]])
    np.testing.assert_allclose(rect.rectify(uv, "left"), uv, atol=1e-6)
    np.testing.assert_allclose(rect.rectify(uv, "right"), uv, atol=1e-6)
    lo, hi = rect.disparity_range_px(5.0, 15.0)
    f = rig.focal_px
    assert lo == pytest.approx(f * 0.5 / 15.0, rel=1e-9)
    assert hi == pytest.approx(f * 0.5 / 5.0, rel=1e-9)


def test_stereo_matches_pair_the_same_model_corner(pair, rig):
    gl, gr, T = pair
    cfg = FrontEndConfig()
    cl, cr = detect_corners(gl, cfg), detect_corners(gr, cfg)
    pairs = match_stereo(Rectifier.from_camera_json(rig.to_json()), gl, gr, cl.uv, cr.uv, cfg)
    vis = np.flatnonzero(T["visible"])
    jl, dl = _nearest(cl.uv[pairs[:, 0]], T["uv_left"][vis])
    jr, dr = _nearest(cr.uv[pairs[:, 1]], T["uv_right"][vis])
    labelled = (dl < 1.5) & (dr < 1.5)
    assert labelled.sum() >= 8
    assert np.all(jl[labelled] == jr[labelled])          # no wrong left/right association


def test_kabsch_matches_scipy_align_vectors():
    rng = np.random.default_rng(11)
    A = rng.normal(size=(8, 3))
    R_true = Rotation.random(random_state=5).as_matrix()
    t_true = np.array([0.3, -0.2, 9.0])
    B = A @ R_true.T + t_true
    R, t = kabsch(A, B)
    Rs, _ = Rotation.align_vectors(B - B.mean(0), A - A.mean(0))  # maps A-vectors onto B
    np.testing.assert_allclose(R, Rs.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(t, t_true, atol=1e-9)


def test_ransac_rejects_non_rigid_points():
    rng = np.random.default_rng(2)
    m = RigidMap()
    P = rng.uniform(-1, 1, size=(12, 3))
    C = np.tile(np.eye(3) * 1e-6, (12, 1, 1))                  # 1 mm sigma
    for i in range(12):
        m.add_or_update(i, P[i], C[i], np.eye(3), np.zeros(3))
    R = Rotation.from_rotvec([0.1, -0.05, 0.2]).as_matrix()
    t = np.array([0.0, 0.1, 10.0])
    obs = P @ R.T + t + rng.normal(0, 1e-3, P.shape)
    obs[[3, 7]] += [0.05, -0.04, 0.06]                         # two points 9 cm off
    R_f, t_f, inl = m.fit(np.arange(12), obs, C, rng, 60, 16.27, 0.0)
    assert not inl[3] and not inl[7] and inl.sum() == 10
    assert np.rad2deg(Rotation.from_matrix(R_f @ R.T).magnitude()) < 0.2
    np.testing.assert_allclose(t_f, t, atol=3e-3)


def test_stereo_cov_reduces_to_independent_errors_and_grows_laterally_with_correlation():
    from pipeline.frontend import FrontEnd
    from pipeline.rig import StereoRig
    from scenes.config import PAPER_SCENARIO, load_scenario

    rig = StereoRig.from_config(load_scenario(PAPER_SCENARIO).camera, resolution_px=(512, 512))
    p = np.array([[0.3, -0.2, 9.9], [-0.5, 0.4, 10.2]])
    uv_l, uv_r = rig.project(p, "left")[0], rig.project(p, "right")[0]
    sigma = np.array([0.4, 0.6])
    _, C_ref = rig.triangulate(uv_l, uv_r, sigma)
    fe0 = FrontEnd(rig.to_json(), replace(FrontEndConfig(), lr_error_correlation=0.0))
    np.testing.assert_allclose(fe0._stereo_cov(p, sigma), C_ref, rtol=1e-9, atol=0)
    fe7 = FrontEnd(rig.to_json(), replace(FrontEndConfig(), lr_error_correlation=0.7))
    # on the rig's axis of symmetry a shared pixel error moves the point sideways (x, y:
    # variance x (1 + rho)) and cancels in the disparity (z: variance x (1 - rho))
    q = np.array([[0.25, 0.0, 9.9], [0.25, 0.0, 12.0]])
    C0 = fe0._stereo_cov(q, sigma)
    C7 = fe7._stereo_cov(q, sigma)
    np.testing.assert_allclose(np.diagonal(C7, axis1=1, axis2=2),
                               np.diagonal(C0, axis1=1, axis2=2) * [1.7, 1.7, 0.3], rtol=1e-6)


def test_residual_m2_is_chi2_for_fixed_points_and_large_for_a_sliding_one():
    rng = np.random.default_rng(4)
    A = rng.uniform(-1, 1, (40, 3))
    m = RigidMap()
    C = np.tile(np.eye(3) * 1e-6, (40, 1, 1))                  # 1 mm sigma
    for i in range(40):
        m.add_or_update(i, A[i], C[i] * 1e-4, np.eye(3), np.zeros(3))   # well-known map
    obs = A + rng.normal(0, 1e-3, A.shape)
    obs[0] += [0.01, 0.0, 0.0]                                  # slid by 1 cm = 10 sigma
    m2 = m.residual_m2(np.arange(40), obs, C, np.eye(3), np.zeros(3), 0.0)
    assert 1.8 < np.mean(m2[1:]) < 4.5                         # E chi²(3) = 3
    assert m2[0] > 50.0


def test_map_floor_is_split_along_and_across_the_line_of_sight():
    from pipeline.frontend.rigid_map import floor_cov

    p = np.array([[0.0, 0.0, 10.0], [3.0, 0.0, 4.0]])
    F = floor_cov(p, along_m=0.003, across_m=0.001)
    los = p / np.linalg.norm(p, axis=1, keepdims=True)
    perp = np.cross(los, [0.0, 1.0, 0.0])
    for k in range(2):
        assert np.isclose(los[k] @ F[k] @ los[k], 0.003**2)
        assert np.isclose(perp[k] @ F[k] @ perp[k], 0.001**2)
        np.testing.assert_allclose(F[k], F[k].T)
    np.testing.assert_allclose(floor_cov(p, 0.003, 0.003), np.tile(np.eye(3) * 9e-6, (2, 1, 1)))
    # at 2048 px width the across part is a quarter of the 512 px one
    cfg = FrontEndConfig()
    assert cfg.map_floor_across(512) == cfg.map_floor_across_m
    assert np.isclose(cfg.map_floor_across(2048), cfg.map_floor_across_m / 4)


def test_width_rules_of_the_appearance_bounds_the_edge_shift_and_blur():
    cfg = FrontEndConfig()
    for w in (256, 512, 1024):
        assert cfg.appearance_bound_px(cfg.emit_offset_max_px, w) == cfg.emit_offset_max_px
    assert np.isclose(cfg.appearance_bound_px(cfg.emit_dv_max_px, 2048), 2 * cfg.emit_dv_max_px)
    # the edge junction's allowed shift: scaled with the width, and twice more at 2048 px
    assert cfg.edge_max_shift(512) == cfg.edge_max_shift_px
    assert np.isclose(cfg.edge_max_shift(1024), 2 * cfg.edge_max_shift_px)
    assert np.isclose(cfg.edge_max_shift(2048), 8 * cfg.edge_max_shift_px)
    # the edge fit's smoothing: the cornerSubPix one up to 1024 px (no second image), half
    # of it at 2048 px
    rng = np.random.default_rng(0)
    for w in (512, 1024):
        assert cfg.edge_blur(w) == cfg.px(cfg.refine_blur_px, w)
        g = rng.random((64, w)).astype(np.float32)
        assert edge_image(g, cfg) is None
    assert np.isclose(cfg.edge_blur(2048), 0.5 * cfg.px(cfg.refine_blur_px, 2048))
    g = rng.random((64, 2048)).astype(np.float32)
    np.testing.assert_array_equal(edge_image(g, cfg),
                                  cv2.GaussianBlur(g, (0, 0), cfg.edge_blur(2048)))
    assert edge_image(g, replace(cfg, edge_blur_px=None)) is None


def test_a_3_mm_step_across_the_view_is_flagged_only_under_the_pixel_scaled_floor():
    """A tracked corner that steps onto the next vertex, 3 mm across the line of sight
    (2.3 px at 2048² and 10 m), with the stereo noise of that resolution (0.5 mm across,
    6 mm in depth), over 40 frames: a 3 mm floor across hides it, the pixel-scaled one
    flags it in most frames (E χ² ≈ 14 against the 7.81 gate)."""
    rng = np.random.default_rng(6)
    A = rng.uniform(-1, 1, (30, 3)) + [0.0, 0.0, 10.0]
    C = np.tile(np.diag([0.5e-3, 0.5e-3, 6e-3]) ** 2, (30, 1, 1))
    m = RigidMap()
    for i in range(30):
        m.add_or_update(i, A[i], C[i] / 100.0, np.eye(3), np.zeros(3))
    cfg = FrontEndConfig()
    across = cfg.map_floor_across(2048)
    flagged_iso, flagged_px, others_px = [], [], []
    for _ in range(40):
        obs = A + rng.normal(size=A.shape) * [0.5e-3, 0.5e-3, 6e-3]
        obs[0] += [0.0, 0.003, 0.0]
        m2_iso = m.residual_m2(np.arange(30), obs, C, np.eye(3), np.zeros(3), 0.003)
        m2_px = m.residual_m2(np.arange(30), obs, C, np.eye(3), np.zeros(3), 0.003, across)
        flagged_iso.append(m2_iso[0] > cfg.emit_gate)
        flagged_px.append(m2_px[0] > cfg.emit_gate)
        others_px.append(np.mean(m2_px[1:] > cfg.emit_gate))
    assert np.mean(flagged_iso) < 0.1
    assert np.mean(flagged_px) > 0.6
    assert np.mean(others_px) < 0.08          # their noise is inside the widened covariance


def _wedge(c: np.ndarray, a1: float, a2: float, size: int = 48, ss: int = 8,
           blur_px: float = 0.7) -> np.ndarray:
    """(size, size) float32 image of a bright wedge from vertex ``c`` [px] between the
    directions a1..a2 [rad], pixel-area anti-aliased (ss² samples) and Gaussian blurred."""
    ys, xs = np.mgrid[0:size * ss, 0:size * ss]
    x, y = (xs + 0.5) / ss - 0.5, (ys + 0.5) / ss - 0.5   # pixel centres at integers
    ang = np.mod(np.arctan2(y - c[1], x - c[0]) - a1, 2 * np.pi)
    img = (ang < a2 - a1).astype(np.float32)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA) * 0.8 + 0.05
    return cv2.GaussianBlur(img, (0, 0), blur_px)


def test_edge_junction_removes_the_l_corner_bias_of_cornersubpix():
    rng = np.random.default_rng(3)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    e_csp, e_edge = [], []
    for _ in range(30):
        c = 24.0 + rng.uniform(-0.5, 0.5, 2)
        a1 = rng.uniform(0.0, 2 * np.pi)
        img = _wedge(c, a1, a1 + rng.uniform(np.radians(60), np.radians(120)))
        img = img + rng.normal(0.0, 0.01, img.shape).astype(np.float32)
        start = (c + rng.uniform(-1.0, 1.0, 2)).astype(np.float32).reshape(1, 1, 2)
        uv_csp = cv2.cornerSubPix(img, start, (3, 3), (-1, -1), crit).reshape(2)
        uv, ok = edge_junction(img, uv_csp, half=10, band=4.0, hole=3.5)
        assert ok
        e_csp.append(np.linalg.norm(uv_csp - c))
        e_edge.append(np.linalg.norm(uv - c))
    rms_csp, rms_edge = np.sqrt(np.mean(np.square(e_csp))), np.sqrt(np.mean(np.square(e_edge)))
    assert rms_edge < 0.15                      # px
    assert rms_edge < 0.7 * rms_csp
    # two parallel edges are no junction
    bar = np.zeros((48, 48), np.float32)
    bar[:, 20:28] = 0.8
    _, ok = edge_junction(cv2.GaussianBlur(bar, (0, 0), 0.7), np.array([23.5, 24.0]),
                          half=10, band=4.0, hole=3.5)
    assert not ok


def _cut_wedge(c: np.ndarray, a1: float, opening: float, cut_px: float, size: int = 64,
               ss: int = 8, blur_px: float = 1.0) -> np.ndarray:
    """(size, size) float32 image of a bright wedge from vertex ``c`` [px] between the
    directions a1 .. a1 + opening [rad] on a dark ground, its tip cut off ``cut_px`` [px]
    back along both edges (a short third edge), anti-aliased and blurred as :func:`_wedge`."""
    ys, xs = np.mgrid[0:size * ss, 0:size * ss]
    x, y = (xs + 0.5) / ss - 0.5 - c[0], (ys + 0.5) / ss - 0.5 - c[1]
    img = (np.mod(np.arctan2(y, x) - a1, 2 * np.pi) < opening).astype(np.float32)
    bisector = a1 + opening / 2
    img[x * np.cos(bisector) + y * np.sin(bisector) < cut_px * np.cos(opening / 2)] = 0.0
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA) * 0.8 + 0.01
    return cv2.GaussianBlur(img, (0, 0), blur_px)


def test_the_edge_agreement_check_drops_corners_that_are_no_clean_two_edge_junction():
    """edge_agree_px (opt-in, notes §41): a corner whose junction moves by more than it
    when fitted again in the smaller window is not used.  Sharp corners pass; a tip cut
    5 px back, whose large-window fit sees only the two long edges, mostly does not.  Off
    (the default), both pass.  In a 2048 px wide image, where the check's windows differ
    most."""
    rng = np.random.default_rng(5)
    on, off = FrontEndConfig(edge_agree_px=0.125), FrontEndConfig()
    assert off.edge_agree_px is None and on.edge_agree(2048) == pytest.approx(1.0)
    kept = {(cut, name): [] for cut in (0.0, 5.0) for name in ("on", "off")}
    for cut in (0.0, 5.0):
        for _ in range(20):
            c = 32.0 + rng.uniform(-0.5, 0.5, 2)
            wedge = _cut_wedge(c, rng.uniform(0.0, 2 * np.pi),
                               rng.uniform(np.radians(70), np.radians(110)), cut)
            img = np.full((64, 2048), 0.01, np.float32)
            img[:, 1000:1064] = wedge + rng.normal(0.0, 0.005, wedge.shape).astype(np.float32)
            start = (c + [1000.0, 0.0] + rng.uniform(-1.0, 1.0, 2))[None]
            for name, cfg in (("on", on), ("off", off)):
                kept[cut, name].append(bool(refine_corners(img, start, cfg, (1e-6, 0.0))[1][0]))
    rate = {k: np.mean(v) for k, v in kept.items()}
    assert rate[0.0, "on"] >= 0.9 and rate[0.0, "off"] >= 0.9 and rate[5.0, "off"] >= 0.9
    assert rate[5.0, "on"] <= 0.5, rate


def test_corners_of_a_saturated_face_are_kept_and_glint_corners_dropped():
    """A face driven into saturation is no glint (60 s 512² run, frames 190-210 and
    370-410: the lit panel saturates 18-48 % of the image); a small saturated blob is."""
    cfg = FrontEndConfig()
    g = np.full((512, 512), 0.05, np.float32)     # px sizes in the config are at 512 px
    g[80:400, 80:400] = 1.0                        # saturated face, 102 400 px² ...
    g[200:260, 200:260] = 0.4                      # ... with a grey bar end on it
    g[430:446, 430:446] = 1.0                      # glint, 16 x 16 px ...
    g[436:446, 436:446] = 0.4                      # ... notched: an L of 156 px²
    g = cv2.GaussianBlur(g, (0, 0), 0.7)
    assert 156 < cfg.glint_max_area_px < 320 * 320 - 60 * 60
    mask = glint_mask(g, cfg)
    assert mask[432, 432] and not mask[150, 150]
    start = np.array([[200.5, 200.5], [259.0, 259.0], [436.5, 436.5]])   # concave corners
    _, ok, _ = refine_corners(g, start, cfg, (1e-6, 0.0))
    assert ok[0] and ok[1] and not ok[2], ok


def test_detections_refined_onto_one_corner_are_merged(pair):
    gl, _, _ = pair
    cfg = FrontEndConfig()
    c = detect_corners(gl, cfg)
    D = np.linalg.norm(c.uv[:, None, :] - c.uv[None, :, :], axis=2) + np.eye(len(c.uv)) * 1e9
    assert D.min() >= cfg.detect_merge_px


def _two_layer_pair(rig, z_front_m: float, z_back_m: float, ss: int = 3):
    """Left and right images [0, 1] of a front plate (plane z = z_front_m, cam) occupying
    x > -0.1 m and y < x, in front of a back wall (z = z_back_m) that is bright for
    x > 0.1 m: the plate's corner (-0.1, -0.1) is an L-corner of one plane; the wall's edge
    x = 0.1 ends at the plate's oblique edge, an occlusion T-junction.  Supersampled
    ss x ss per pixel.  Also returns the analytic pixels of both vertices per camera."""
    W, H = rig.width, rig.height
    K = np.asarray(rig.K, float)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(W)[None, :, None, None] + offs[None, None, None, :])
    v = (np.arange(H)[:, None, None, None] + offs[None, None, :, None])
    u, v = np.broadcast_arrays(u, v)
    out, vert = {}, {}
    for cam, cx_m in (("left", 0.0), ("right", 0.5)):         # right centre at x = +0.5 m
        rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        xf, yf = cx_m + rx * z_front_m, ry * z_front_m
        xb = cx_m + rx * z_back_m
        plate = (xf > -0.1) & (yf < xf)
        img = np.where(plate, 0.8, np.where(xb > 0.1, 0.45, 0.05))
        out[cam] = img.mean(axis=(2, 3))
        proj = lambda X, Y, Z: np.array([K[0, 0] * (X - cx_m) / Z + K[0, 2],
                                         K[1, 1] * Y / Z + K[1, 2]])
        # T-junction: the wall edge's ray x_b = 0.1 meets the plate edge y_f = x_f
        u_t = K[0, 0] * (0.1 - cx_m) / z_back_m + K[0, 2]
        x_f = cx_m + (u_t - K[0, 2]) / K[0, 0] * z_front_m
        vert[cam] = {"L": proj(-0.1, -0.1, z_front_m), "T": proj(x_f, x_f, z_front_m)}
    return out["left"], out["right"], vert


def test_occlusion_t_junction_is_off_the_epipolar_line_and_l_corner_is_not(rig):
    """The emission gate emit_dv_max_px: a wall edge 8 cm behind an oblique plate edge
    (disparity difference 0.78 px at 10 m) meets it at a different image row in the two
    views (Δv = −slope·Δd, slope 1 here); the plate's own L-corner has Δv ≈ 0.  Both
    vertices refined by the front end's tracking refinement (refine_corners) from 1 px off."""
    cfg = FrontEndConfig()
    gl, gr, vert = _two_layer_pair(rig, 10.0, 10.08)
    gl, gr = to_gray(gl), to_gray(gr)
    rect = Rectifier.from_camera_json(rig.to_json())
    f_b = rig.focal_px * 0.5
    dv_expected = -(f_b / 10.0 - f_b / 10.08)                      # px, slope 1
    assert vert["left"]["T"][1] - vert["right"]["T"][1] == pytest.approx(dv_expected, abs=1e-9)
    dv = {}
    for name in ("L", "T"):
        uv = {}
        for side, g in (("left", gl), ("right", gr)):
            uv0 = vert[side][name] + np.array([0.7, -0.6])
            r, ok, _ = refine_corners(g, uv0[None], cfg, noise_model(g))
            assert ok[0] and np.linalg.norm(r[0] - vert[side][name]) < 0.75    # px
            uv[side] = r
        dv[name] = float(rect.rectify(uv["left"], "left")[0, 1]
                         - rect.rectify(uv["right"], "right")[0, 1])
    assert abs(dv["L"]) < 0.1                                           # px
    assert dv["T"] == pytest.approx(dv_expected, abs=0.25)             # refined: -0.61
    assert abs(dv["T"]) > cfg.emit_dv_max_px


def test_epipolar_offset_finds_a_biased_right_vertex(rig):
    """stereo.epipolar_offset: with the right pixel of a textured pair placed 0.5 px too
    far right along the epipolar line the best shift is −0.5 px; placed right, ≈ 0."""
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.random((512, 512)).astype(np.float32), (0, 0), 2.0)
    d = 97.3                                            # disparity [px]
    M = np.float32([[1, 0, -d], [0, 1, 0]])            # right(u) = left(u + d)
    gl, gr = tex, cv2.warpAffine(tex, M, (512, 512), flags=cv2.INTER_CUBIC)
    uv_l = np.array([[300.0, 250.0], [320.3, 200.7]])
    uv_r = uv_l - [d, 0.0]
    e = np.tile([1.0, 0.0], (2, 1))
    cfg = FrontEndConfig()
    s0, peak = epipolar_offset(gl, gr, uv_l, uv_r, e, 4, cfg.offset_search_px, cfg.offset_step_px)
    s1, _ = epipolar_offset(gl, gr, uv_l, uv_r + [0.5, 0.0], e, 4, cfg.offset_search_px,
                            cfg.offset_step_px)
    np.testing.assert_allclose(s0, 0.0, atol=0.1)        # px (bilinear patch sampling: 0.05)
    np.testing.assert_allclose(s1, -0.5, atol=0.1)
    assert np.all(peak > 0.99)
    rect = Rectifier.from_camera_json(rig.to_json())
    dirs, gain = rect.epipolar_direction(uv_r, "right")
    np.testing.assert_allclose(dirs, e, atol=1e-6)                      # parallel rig
    np.testing.assert_allclose(gain, 1.0, atol=1e-6)


def test_emission_falls_back_to_the_nearest_gate_failures_below_three_points(rig):
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.frontend import _Track
    rng = np.random.default_rng(3)
    g = rng.uniform(0.2, 0.8, (512, 512)).astype(np.float32)
    pts = {i: [0.1 * i, 0.05 * i, 10.0] for i in range(4)}

    def setup(cfg):
        fe = FrontEnd(rig.to_json(), cfg)
        for i, p in pts.items():
            fe.map.add_or_update(i, np.array(p), np.eye(3) * 1e-6, np.eye(3), np.zeros(3))
        n = 10_000                            # long histories: this frame's sample is noise
        dv = {0: 0.0, 1: 0.0, 2: 0.5, 3: 0.9}  # mean rectified row difference [px]
        fe.tracks = [_Track(id=i, uv_l=np.array([200.0 + 20 * i, 250.0]),
                            uv_r=np.array([180.0 + 20 * i, 250.0]), inlier_frames=9,
                            m2_now=1.0, m2_stated=1.0, ncc_sum=0.99 * n, ncc_n=n,
                            dv_sum=dv[i] * n)
                     for i in range(4)]
        fe._inlier_now = set(range(4))
        fe._n_fits = 10
        return fe

    fe = setup(FrontEndConfig())
    frame, _ = fe._emit(0.0, g, g)
    assert list(frame.ids) == [0, 1, 2] and fe.timing.counters["emit_fallback"] == 1
    fe = setup(replace(FrontEndConfig(), emit_min_points=0))
    frame, _ = fe._emit(0.0, g, g)
    assert list(frame.ids) == [0, 1] and fe.timing.counters["emit_fallback"] == 0


def test_emission_makes_up_three_points_with_young_tracks_only_when_they_suffice(rig):
    """emit_young_fallback: two confirmed tracks pass, the rest are young (rigid-fit inliers
    for 1-4 of the 5 frames n_confirm asks): the longest-confirmed young one that passes the
    gates makes up the third point (not the one failing the row gate, not the newest); with
    one confirmed track and one young one nothing is added (still a gap), nor with the key
    off."""
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.frontend import _Track
    g = np.random.default_rng(7).uniform(0.2, 0.8, (512, 512)).astype(np.float32)
    frames_in = {0: 9, 1: 9, 2: 2, 3: 4, 4: 3}
    dv = {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.9, 4: 0.0}       # 3 fails the row gate [px]

    def emitted(cfg, ids):
        fe = FrontEnd(rig.to_json(), cfg)
        n = 10_000                            # long histories: this frame's sample is noise
        for i in ids:
            fe.map.add_or_update(i, np.array([0.1 * i, 0.05 * i, 10.0]), np.eye(3) * 1e-6,
                                 np.eye(3), np.zeros(3))
        fe.tracks = [_Track(id=i, uv_l=np.array([200.0 + 20 * i, 250.0]),
                            uv_r=np.array([180.0 + 20 * i, 250.0]),
                            inlier_frames=frames_in[i], m2_now=1.0, m2_stated=1.0,
                            ncc_sum=0.99 * n, ncc_n=n, dv_sum=dv[i] * n) for i in ids]
        fe._inlier_now, fe._n_fits = set(ids), 10
        frame, _ = fe._emit(0.0, g, g)
        return list(frame.ids), fe.timing.counters["emit_young"]

    assert emitted(FrontEndConfig(), range(5)) == ([0, 1, 4], 1)
    assert emitted(FrontEndConfig(), [0, 2]) == ([0], 0)
    assert emitted(replace(FrontEndConfig(), emit_young_fallback=False), range(5)) == ([0, 1], 0)


def _four_mapped_tracks(rig, cfg, **fields):
    """A FrontEnd whose map holds four points at ~10 m and whose four seen tracks on them
    are rigid-fit inliers of 9 frames with a long NCC history (this frame's is noise) and
    map residuals of 1; ``fields``: a track field -> its four values, set over those."""
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.frontend import _Track
    fe = FrontEnd(rig.to_json(), cfg)
    for i in range(4):
        fe.map.add_or_update(i, np.array([0.1 * i, 0.05 * i, 10.0]), np.eye(3) * 1e-6,
                             np.eye(3), np.zeros(3))
    base = dict(inlier_frames=9, m2_now=1.0, m2_stated=1.0, ncc_sum=0.99 * 10_000,
                ncc_n=10_000)
    fe.tracks = [_Track(id=i, uv_l=np.array([200.0 + 20 * i, 250.0]),
                        uv_r=np.array([180.0 + 20 * i, 250.0]),
                        **(base | {k: v[i] for k, v in fields.items()})) for i in range(4)]
    fe._inlier_now, fe._n_fits = set(range(4)), 10
    return fe


def test_a_row_its_own_covariance_cannot_hold_on_its_map_point_is_not_emitted(rig):
    """emit_gate_stated: inside the map's floor (m2_now below emit_gate) but 20 > 16.27
    with the stated covariance alone (the end of a sliding track): held back; with the gate
    off it is emitted, and no fallback fills its place while three others pass."""
    g = np.random.default_rng(5).uniform(0.2, 0.8, (512, 512)).astype(np.float32)

    def emitted(cfg):
        fe = _four_mapped_tracks(rig, cfg, m2_now=[2.0] * 4, m2_stated=[1.0, 20.0, 3.0, 16.0])
        frame, _ = fe._emit(0.0, g, g)
        return list(frame.ids), fe.timing.counters["emit_fallback"]

    assert emitted(FrontEndConfig()) == ([0, 2, 3], 0)
    assert emitted(replace(FrontEndConfig(), emit_gate_stated=np.inf)) == ([0, 1, 2, 3], 0)


def test_the_drift_all_tracks_share_is_taken_out():
    """_drift_less_shared: nine tracks over a 400 px wide view whose drifts are one small
    turn of the whole view (a shift and a rotation-scale about the centre, up to 0.2 px a
    frame) with 0.01 px of noise, and a tenth that slides 0.3 px a frame more: the nine are
    left with their noise, the tenth with its slide; with three tracks, their median."""
    from pipeline.frontend.frontend import _drift_less_shared
    rng = np.random.default_rng(3)
    uv = rng.uniform(800, 1200, (10, 2))
    d = uv - uv.mean(axis=0)
    field = np.array([0.05, -0.03]) + d @ np.array([[2e-4, 3e-4], [-3e-4, 2e-4]])
    drift = field + rng.normal(0, 0.01, (10, 2))
    drift[4] += [0.3, 0.0]
    left = _drift_less_shared(uv, drift)
    assert np.abs(field).max() > 0.1                  # the shared part is not small
    np.testing.assert_allclose(np.delete(left, 4, axis=0), 0.0, atol=0.04)
    np.testing.assert_allclose(left[4], [0.3, 0.0], atol=0.04)
    three = np.array([[0.1, 0.0], [0.12, 0.01], [0.5, 0.0]])
    np.testing.assert_allclose(_drift_less_shared(uv[:3], three),
                               three - np.median(three, axis=0))


def test_the_sigma_handed_over_widens_with_the_slide_rate(rig):
    """emit_sigma_per_rate = 4: rows whose tracks drift 0.2 and 0.1 px a frame are handed
    over with σ = hypot(σ, 4 × rate) and the covariance of that σ (the triangulation's
    scales with σ²), the others as built; the same rows either way."""
    g = np.random.default_rng(5).uniform(0.2, 0.8, (512, 512)).astype(np.float32)
    rate = [0.0, 0.2, 0.0, 0.1]

    def emitted(cfg):
        return _four_mapped_tracks(rig, cfg, sigma=[0.5] * 4, rate_now_px=rate)._emit(0.0, g, g)

    base, obs0 = emitted(FrontEndConfig())
    wide, obs = emitted(replace(FrontEndConfig(), emit_sigma_per_rate=4.0))
    assert list(wide.ids) == list(base.ids) == [0, 1, 2, 3]
    want = np.hypot(0.5, 4.0 * np.array(rate))
    np.testing.assert_allclose(obs.sigma_px, want)
    np.testing.assert_allclose(obs0.sigma_px, 0.5)
    np.testing.assert_allclose(wide.p_cam, base.p_cam)
    np.testing.assert_allclose(wide.cov_cam, base.cov_cam * (want / 0.5)[:, None, None] ** 2)


def test_rows_off_their_map_points_projection_are_held_back_down_to_the_keep_count(rig):
    """emit_residual_max_px = 1 px: of twelve rows that pass every other gate, the four
    whose corners lie 1.2-3 px from their map point's projection (px_now) are held back;
    of ten, only the two worst, so that emit_residual_keep = 8 are handed over; with the
    gate off all are; at the default 1.5 px the two over it go.  With
    emit_residual_scale = 2 the gate is twice the rows' median residual (0.99 px) where
    that is wider: only the rows at 2 and 3 px go."""
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.frontend import _Track
    g = np.random.default_rng(5).uniform(0.2, 0.8, (512, 512)).astype(np.float32)
    far = {3: 3.0, 5: 1.2, 7: 2.0, 9: 1.5}

    def emitted(cfg, n):
        fe = FrontEnd(rig.to_json(), cfg)
        for i in range(n):
            fe.map.add_or_update(i, np.array([0.05 * i, 0.03 * i, 10.0]), np.eye(3) * 1e-6,
                                 np.eye(3), np.zeros(3))
        fe.tracks = [_Track(id=i, uv_l=np.array([100.0 + 25 * i, 250.0]),
                            uv_r=np.array([80.0 + 25 * i, 250.0]), inlier_frames=9,
                            m2_now=1.0, m2_stated=1.0, px_now=far.get(i, 0.99),
                            ncc_sum=0.99 * 10_000, ncc_n=10_000) for i in range(n)]
        fe._inlier_now, fe._n_fits = set(range(n)), 10
        frame, _ = fe._emit(0.0, g, g)
        return list(frame.ids), fe.timing.counters["held_back_residual"]

    gate = replace(FrontEndConfig(), emit_residual_max_px=1.0, emit_residual_keep=8)
    assert emitted(gate, 12) == ([0, 1, 2, 4, 6, 8, 10, 11], 4)
    assert emitted(gate, 10) == ([0, 1, 2, 4, 5, 6, 8, 9], 2)
    assert emitted(replace(gate, emit_residual_max_px=None), 12) == (list(range(12)), 0)
    assert emitted(FrontEndConfig(), 12) == ([0, 1, 2, 4, 5, 6, 8, 9, 10, 11], 2)  # 1.5 px
    assert emitted(replace(gate, emit_residual_scale=2.0), 12) == (
        [0, 1, 2, 4, 5, 6, 8, 9, 10, 11], 2)
    assert emitted(replace(gate, emit_residual_scale=0.5), 12) == emitted(gate, 12)


def test_reidentify_finds_the_lost_point_among_many_and_skips_ambiguous_detections(rig):
    """FrontEnd._reidentify with 2000 lost mapped points out of the image and three in it:
    the detection pair at a lost point's predicted pixels gets its id back; a point with two
    detections within two gates, or one predicted within two gates of another, does not."""
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.detect import Corners
    fe = FrontEnd(rig.to_json(), replace(FrontEndConfig(), reid_ncc_min=-1.0))
    far = np.column_stack([np.linspace(-30, 30, 2000), np.full(2000, 30.0), np.full(2000, 10.0)])
    pts = {**{1000 + i: p for i, p in enumerate(far)},              # out of view
           1: [0.3, 0.2, 10.0], 2: [-0.4, -0.3, 10.0],
           3: [0.1, -0.5, 10.0], 4: [0.1 + 0.002, -0.5, 10.0]}       # 3, 4: 1 px apart
    for i, p in pts.items():
        fe.map.add_or_update(i, np.asarray(p, float), np.eye(3) * 1e-6, np.eye(3), np.zeros(3))
    fe._pose = (np.eye(3), np.zeros(3))
    P = np.array([pts[1], pts[2], pts[3]])
    uvl, uvr = rig.project(P, "left")[0], rig.project(P, "right")[0]
    uvl = np.vstack([uvl, uvl[1] + [1.0, 0.0]])                      # point 2: two detections
    uvr = np.vstack([uvr, uvr[1] + [1.0, 0.0]])
    g = np.full((rig.height, rig.width), 0.5, np.float32)
    cl = Corners(uv=uvl, sigma_px=np.full(len(uvl), 0.3))
    cr = Corners(uv=uvr, sigma_px=np.full(len(uvr), 0.3))
    claimed_l, claimed_r = np.zeros(len(uvl), bool), np.zeros(len(uvr), bool)
    fe._reidentify(g, g, cl, cr, claimed_l, claimed_r)
    assert [tr.id for tr in fe.tracks] == [1]
    np.testing.assert_allclose(fe.tracks[0].uv_l, uvl[0])
    assert claimed_l.tolist() == [True, False, False, False]


def _sliding_point_run(rig, cfg, depth_noise_m=0.0):
    """FrontEnd._fit_map over 30 frames of a target that turns and moves: eight body-fixed
    points and one (id 8) that slides across the view at 0.3 px a frame, every row fused
    into its map point, all under a stated σ of 15 mm (wide, as the σ stated at 2048² is:
    notes §34), and each frame a new track not in the map ahead of them.  The corners
    have 0.3 px of noise; the 3-D points are the true ones with 1 mm of noise and
    ``depth_noise_m`` [m] more along the line of sight (the triangulation's error is
    mostly in depth), so the map points carry a depth error.  Returns {id: frame
    dropped}, the counters, (drift_gate_px on) point 0's pixel residual at frame 1 as kept
    and as recomputed and px_now with the larger of the two images' residuals, and the
    front end."""
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.frontend import _Track
    P = np.column_stack([np.random.default_rng(11).uniform(-0.6, 0.6, (9, 2)),
                         np.random.default_rng(12).uniform(-0.4, 0.4, 9)])
    slide = np.array([0.3 * 10.0 / rig.focal_px, 0.0, 0.0])       # 0.3 px a frame [m]
    C = np.eye(3) * 0.015**2

    def pose(k):                                  # body -> camera at frame k
        return (Rotation.from_rotvec([0.002 * k, 0.008 * k, -0.004 * k]).as_matrix(),
                np.array([0.01 * k, -0.005 * k, 10.0 + 0.002 * k]))

    rng = np.random.default_rng(13)
    fe = FrontEnd(rig.to_json(), cfg, rng=np.random.default_rng(0))
    fe.tracks = [_Track(id=i, uv_l=np.zeros(2), uv_r=np.zeros(2)) for i in range(9)]
    R0, t0 = pose(0)
    for i in range(9):
        fe.map.add_or_update(i, R0 @ P[i] + t0, C, R0, t0)
    fe._poses, fe._n_fits = [(0, R0, t0)], 10
    dropped_at, first = {}, None
    for k in range(1, 31):
        Rk, tk = pose(k)
        body = P.copy()
        body[8] += k * slide
        new = _Track(id=100 + k, uv_l=np.zeros(2), uv_r=np.zeros(2))
        seen = [new] + list(fe.tracks)
        pts = {tr.id: Rk @ body[tr.id] + tk for tr in seen if tr.id < 100}
        pts[new.id] = Rk @ np.array([0.7, 0.7, 0.0]) + tk
        for tr in seen:
            tr.uv_l = rig.project(pts[tr.id][None], "left")[0][0] + rng.normal(0, 0.3, 2)
            tr.uv_r = rig.project(pts[tr.id][None], "right")[0][0] + rng.normal(0, 0.3, 2)
        before = fe.map.points(np.array([0]))[0] if k == 1 else None
        fe._frame = k
        p = np.array([pts[tr.id] for tr in seen]) + rng.normal(0, 1e-3, (len(seen), 3))
        if depth_noise_m > 0:
            p += (rng.normal(0, depth_noise_m, (len(seen), 1))
                  * p / np.linalg.norm(p, axis=1, keepdims=True))
        fe._fit_map(seen, p, np.tile(C, (len(seen), 1, 1)))
        if k == 1 and cfg.drift_gate_px > 0:   # residual of point 0 before its fusion
            R, t = fe._pose
            q = (R @ before + t)[None]
            tr0 = seen[1]
            e_l = tr0.uv_l - rig.project(q, "left")[0][0]
            e_r = tr0.uv_r - rig.project(q, "right")[0][0]
            first = (tr0.px_hist[-1], (e_l + e_r) / 2, tr0.px_now,
                     max(np.linalg.norm(e_l), np.linalg.norm(e_r)))
        for i in {tr.id for tr in seen if tr.id < 100} - {tr.id for tr in fe.tracks}:
            dropped_at[i] = k
    return dropped_at, fe.timing.counters, first, fe


def test_a_point_sliding_under_a_wide_covariance_is_dropped_by_its_pixel_residual(rig):
    """_sliding_point_run: the map point follows the slide, so its χ² stays under
    drift_gate (the run-ahead is ~4.5 px = 24 mm at 30 frames) and, with drift_gate_px
    off (the default), the point is kept to the end.  Its pixel residual, taken before the
    frame's row is fused, averaged over drift_window frames, passes drift_gate_px = 1.5 px
    once the run-ahead has grown to it (frame ~12); the fixed points, with 0.3 px of
    corner noise, are never dropped."""
    # emit_residual_max_px (an emission gate, set far off here) keeps each image's
    # residual too: px_now, the larger of the two (without the refit, the raw one)
    dropped, counters, first, _ = _sliding_point_run(
        rig, replace(FrontEndConfig(), drift_gate_px=1.5, emit_residual_max_px=1e9,
                     emit_residual_refit=False))
    assert list(dropped) == [8] and 8 <= dropped[8] <= 16
    assert counters["dropped_sliding_px"] == 1 and counters["dropped_drifting"] == 0
    np.testing.assert_allclose(first[0], first[1], atol=1e-9)
    np.testing.assert_allclose(first[2], first[3], atol=1e-9)
    assert first[3] > 0.05                    # 0.3 px corner noise: not a zero by accident
    dropped, counters, _, _ = _sliding_point_run(rig, FrontEndConfig())
    assert dropped == {} and counters["dropped_drifting"] == 0


@pytest.mark.parametrize("depth_noise_m", [0.0, 0.015])
def test_a_point_sliding_on_the_target_is_dropped_by_its_slide_rate(rig, depth_noise_m):
    """_sliding_point_run with slide_rate_px = 0.15 and slide_window = 10 (the other
    slide tests off): the sliding point's corners run away from any fixed point at 0.3 px
    a frame, and it is dropped as soon as the window is full (frame 10, or 11 on noise),
    counted as dropped_sliding_rate; the fixed ones (slope σ ~0.03 px a
    frame) are kept, also when the 3-D points carry 15 mm of depth error.  Measured
    only (emit_sigma_per_rate), nothing is dropped and the sliding point's rate stands
    out."""
    cfg = replace(FrontEndConfig(), slide_rate_px=0.15, slide_window=10)
    dropped, counters, _, _ = _sliding_point_run(rig, cfg, depth_noise_m)
    assert list(dropped) == [8] and 10 <= dropped[8] <= 11
    assert counters["dropped_sliding_rate"] == 1
    assert counters["dropped_drifting"] == counters["dropped_sliding_px"] == 0
    # measured for the σ handed over only (emit_sigma_per_rate): nothing is dropped, and
    # the rates are the slide's and the noise's
    dropped, _, _, fe = _sliding_point_run(
        rig, replace(FrontEndConfig(), emit_sigma_per_rate=4.0, slide_window=10), depth_noise_m)
    rate = {tr.id: tr.rate_now_px for tr in fe.tracks if tr.id < 100}
    assert dropped == {} and rate[8] > 0.2
    assert np.median([v for i, v in rate.items() if i != 8]) < 0.05


def test_the_slide_rate_is_the_drift_left_by_a_fitted_fixed_point(rig):
    """FrontEnd._slide_rate against scipy's least_squares on the model it linearises: a
    point 0.05 m off its map point (in depth mostly) that slides 0.3 px a frame in both
    images, seen at twelve irregular frames (a track misses some) under a pose that turns
    0.5° a frame, corners with 0.05 px of noise.  The full non-linear fit of a fixed
    point plus a pixel drift gives the same drift, and both find the 0.3 px a frame;
    without the point's correction (its map point as it is) the depth error alone would
    read as a drift of its own."""
    from scipy.optimize import least_squares
    from pipeline.frontend import FrontEnd
    fe = FrontEnd(rig.to_json(), FrontEndConfig())
    rng = np.random.default_rng(5)
    f = np.array([3, 4, 5, 7, 8, 9, 10, 12, 13, 14, 15, 17], float)
    m = np.array([0.3, -0.2, 0.1])                       # the map point [m, map frame]
    b = m + np.array([0.004, -0.003, 0.05])              # where the corner really is
    drift = np.array([0.24, -0.18])                      # 0.3 px a frame

    def pose(k):
        return (Rotation.from_rotvec(np.radians([0.3, -0.4, 0.1]) * k).as_matrix(),
                np.array([0.2, -0.1, 10.0]))

    def pixels(point, s, k):
        R, t = pose(k)
        P = (R @ point + t)[None]
        fm = f.mean()
        return (rig.project(P, "left")[0][0] + s * (k - fm),
                rig.project(P, "right")[0][0] + s * (k - fm))

    hist = []
    for k in f:
        uv_l, uv_r = pixels(b, drift, k)
        hist.append((int(k), uv_l + rng.normal(0, 0.05, 2), uv_r + rng.normal(0, 0.05, 2),
                     *pose(k)))

    def resid(x):
        return np.concatenate([np.concatenate(pixels(x[:3], x[3:], k)) - np.concatenate(h[1:3])
                               for k, h in zip(f, hist)])

    ref = least_squares(resid, np.concatenate([m, [0.0, 0.0]]), x_scale=[0.01] * 3 + [0.1] * 2,
                        xtol=1e-12, ftol=1e-12).x[3:]
    got = fe._slide_rate(hist, m)
    np.testing.assert_allclose(got, ref, atol=0.01)
    np.testing.assert_allclose(got, drift, atol=0.03)
    # the same corners against the uncorrected map point: a drift that is not there
    still = [(k, *pixels(b, np.zeros(2), k), *pose(k)) for k in f.astype(int)]
    uv = np.array([(h[1] + h[2]) / 2 for h in still])
    P = np.array([pose(k)[0] @ m + pose(k)[1] for k in f])
    raw = np.polyfit(f, uv - (rig.project(P, "left")[0] + rig.project(P, "right")[0]) / 2, 1)[0]
    assert np.linalg.norm(raw) > 0.05
    assert np.linalg.norm(fe._slide_rate(still, m)) < 0.01


def test_the_pixel_space_pose_correction_leaves_the_corner_noise_and_the_hop(rig):
    """FrontEnd._refit_residual: twelve map points at ~10 m seen under a pose that is off
    the fitted one by 0.2° and (4, −3, 8) mm (residuals of ~1 px at 512², as the 3-D fit
    leaves at 2048²), corners with 0.05 px noise and one that hops 2 px: after the
    correction the other rows' residuals are what the true pose gives them (the noise,
    less what the fit absorbs), the hop keeps its 2 px, and with fewer than four rows to
    fit nothing is changed."""
    from pipeline.frontend import FrontEnd
    from pipeline.frontend.frontend import _Track
    rng = np.random.default_rng(21)
    body = np.column_stack([rng.uniform(-0.8, 0.8, (12, 2)), rng.uniform(-0.5, 0.5, 12)])
    R_fit, t_fit = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix(), np.array([0.1, 0, 10])
    dR = Rotation.from_rotvec(np.radians(0.2) * np.array([0.6, 0.8, 0.0])).as_matrix()
    R_true, t_true = dR @ R_fit, t_fit + [0.004, -0.003, 0.008]
    fe = FrontEnd(rig.to_json(), FrontEndConfig())
    for i, b in enumerate(body):
        fe.map.add_or_update(i, R_fit @ b + t_fit, np.eye(3) * 1e-6, R_fit, t_fit)
    noise = rng.normal(0, 0.05, (12, 2, 2))
    hop = np.zeros((12, 2, 2))
    hop[5, 0] = [2.0, 0.0]
    tracks = []
    for i, b in enumerate(body):
        q = (R_true @ b + t_true)[None]
        tracks.append(_Track(id=i, uv_l=rig.project(q, "left")[0][0] + noise[i, 0] + hop[i, 0],
                             uv_r=rig.project(q, "right")[0][0] + noise[i, 1]))
    e_l, e_r = fe._pixel_residual(tracks, (R_fit, t_fit))
    assert np.median(np.linalg.norm(e_l, axis=1)) > 0.5          # the pose error, in px
    r_l, r_r = fe._refit_residual(tracks, (R_fit, t_fit), e_l, e_r, np.ones(12, bool))
    ok = np.arange(12) != 5
    # what is left is the noise less the part the 6 unknowns absorb (~0.02 px RMS here)
    np.testing.assert_allclose(r_l[ok], noise[ok, 0], atol=0.1)
    np.testing.assert_allclose(r_r, noise[:, 1], atol=0.1)
    assert np.sqrt(np.mean((r_l[ok] - noise[ok, 0]) ** 2)) < 0.03
    np.testing.assert_allclose(r_l[5], hop[5, 0] + noise[5, 0], atol=0.1)
    use = np.zeros(12, bool)
    use[:3] = True
    same = fe._refit_residual(tracks, (R_fit, t_fit), e_l, e_r, use)
    assert same[0] is e_l and same[1] is e_r
