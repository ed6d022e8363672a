"""Mitsuba stereo rendering: projection pinned to OpenCV, light, files, seeds, recompiles."""

import numpy as np
import pytest

from scenes.config import PAPER_SCENARIO, load_scenario

pytestmark = pytest.mark.render

SCN = load_scenario(PAPER_SCENARIO)


def small(res=64, spp=8, **more):
    return SCN.with_overrides(**{"render.resolution_px": [res, res], "render.spp": spp, **more})


@pytest.fixture(scope="module")
def truth3():
    from pipeline.truth import simulate_truth
    return simulate_truth(SCN, t=np.array([0.0, 0.1, 0.2]))


def test_mitsuba_to_opencv_flip_and_fov():
    from pipeline.render import R_CAM_FROM_MITSUBA, camera_fov_deg, camera_to_world
    from pipeline.rig import StereoRig
    rig = StereoRig.from_config(SCN.camera)
    np.testing.assert_array_equal(R_CAM_FROM_MITSUBA, np.diag([-1.0, -1.0, 1.0]))
    # tan(fov/2) = (W/2)/f: 2048 px, f = 7812.5 px -> 14.9345 deg
    assert abs(camera_fov_deg(rig) - 2 * np.rad2deg(np.arctan(1024 / 7812.5))) < 1e-9
    T = camera_to_world(rig, "right")
    np.testing.assert_allclose(T[:3, 3], [0.5, 0.0, 0.0], atol=1e-12)   # baseline along +x_cam


@pytest.mark.parametrize("roi, posed", [(None, False), ((40, 72, 160, 112), False),
                                        (None, True), ((40, 72, 160, 112), True)])
def test_bright_spheres_land_where_cv2_projects_them(roi, posed):
    """Pins the axis flip and the half-pixel convention: <= 0.1 px in both cameras; with a
    region of interest, against the full 256^2 camera's pixel grid shifted by (x0, y0);
    posed: the scene written in a body frame at [R_cam_from_body | p] and the sensors
    moved there (how TargetRenderer renders)."""
    import cv2
    from estimators.rotations import dcm_from_quat
    from pipeline.render import body_from_cam, load_scene, render_pair, render_rig
    from pipeline.rig import StereoRig
    scn = small(256, 64, **{"render.roi_px": roi})
    rig = render_rig(scn)
    full = StereoRig.from_config(scn.camera, scn.render.resolution_px)
    if roi is not None:
        assert (rig.width, rig.height) == roi[2:]
        np.testing.assert_allclose(rig.K[:2, 2], full.K[:2, 2] - roi[:2], atol=1e-12)
    centres = np.array([[0.0, 0.0, 10.0], [0.62, -0.45, 9.0], [-0.35, 0.5, 11.0],
                        [0.25, 0.3, 8.5], [-0.4, -0.4, 9.5]])
    radius = 0.05
    T = None
    c_world = centres
    if posed:
        q = np.array([0.8, -0.3, 0.4, 0.33])
        R_cam_from_body = dcm_from_quat(q / np.linalg.norm(q))
        T = body_from_cam(R_cam_from_body, np.array([0.3, -0.2, 9.9]))
        c_world = centres @ T[:3, :3].T + T[:3, 3]         # the centres in body [m]
        assert np.abs(c_world - centres).max() > 1.0       # really another frame
    content = {f"ball{i}": {"type": "sphere", "center": c.tolist(), "radius": radius,
                            "emitter": {"type": "area",
                                        "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}}
               for i, c in enumerate(c_world)}
    scene = load_scene(content, rig, scn.render, world_from_cam=T)
    images = render_pair(scene, seed=5)
    for cam, img in zip(("left", "right"), images):
        R, t = rig.extrinsics(cam)
        uv_cv, _ = cv2.projectPoints(centres, cv2.Rodrigues(R)[0], t, full.K, np.zeros(5))
        if roi is not None:
            uv_cv = uv_cv - np.array(roi[:2], float)     # full-grid pixel -> ROI pixel
        gray = img.mean(axis=2)
        uv_all = uv_cv.reshape(-1, 2)
        inside = ((uv_all >= 11) & (uv_all < np.array([rig.width, rig.height]) - 11)).all(1)
        assert inside.sum() >= 3, (cam, uv_all)
        for uv in uv_all[inside]:
            u0, v0 = np.rint(uv).astype(int)
            win = gray[v0 - 10:v0 + 11, u0 - 10:u0 + 11]
            assert win.sum() > 50.0, (cam, uv)        # the ball is there at all
            y, x = np.mgrid[v0 - 10:v0 + 11, u0 - 10:u0 + 11]
            c = np.array([(win * x).sum(), (win * y).sum()]) / win.sum()
            assert np.abs(c - uv).max() <= 0.1, (cam, uv, c)


def _renderer(scn):
    from pipeline.render import TargetRenderer
    return TargetRenderer(scn)


def test_eclipse_without_earthshine_is_dark_and_sun_lights_it(truth3):
    r = _renderer(small(64, 4, **{"environment.earthshine": False}))
    k = 0
    r.set_frame(truth3.R_cam_from_body[k], truth3.p_com_cam[k],
                r.light_for(truth3.sun_cam[k], truth3.earth_cam[k], eclipse=True))
    dark = r.render(seed=1)
    assert max(float(im.max()) for im in dark) == 0.0
    r.set_frame(truth3.R_cam_from_body[k], truth3.p_com_cam[k],
                r.light_for(truth3.sun_cam[k], truth3.earth_cam[k], eclipse=False))
    lit = r.render(seed=1)
    for im in lit:
        # a sunlit 0.62-albedo frame at ~37 deg incidence: L ~ 0.62 * 1361 cos / pi > 100
        assert (im.mean(axis=2) > 20.0).mean() > 0.2


@pytest.mark.parametrize("model", ["directional", "envmap"])
def test_earthshine_alone_lights_the_target_faintly(truth3, model):
    r = _renderer(small(64, 8, **{"render.earthshine_model": model}))
    k = 0
    light = r.light_for(truth3.sun_cam[k], -truth3.sun_cam[k], eclipse=True)  # full Earth
    r.set_frame(truth3.R_cam_from_body[k], truth3.p_com_cam[k], light)
    left, _ = r.render(seed=2)
    # 0.3 * 1361 / pi = 130 W/(m^2 sr) of Earth radiance: some light, far below the sun's
    assert 0.0 < left.max() and np.percentile(left, 99) < 200.0


def test_sequence_files_seeds_resume_and_no_recompiles(tmp_path, truth3):
    import json
    from pipeline import sensor as snr
    from pipeline.render_run import iter_render, render_sequence
    # settings no other test uses, so that this process has not compiled its kernels yet
    scn = small(72, 3, **{"render.max_depth": 7, "render.earthshine_spp": 2})
    a = render_sequence(scn, truth3, tmp_path / "a", seed=3, progress=False)
    # kernels compile on the first frame only (KernelHistory: every JIT entry a cache hit)
    assert a["frames_rendered"] == 3 and a["jit_misses_after_first_frame"] == 0
    meta0 = json.loads((tmp_path / "a/images/meta/000000.json").read_text())
    assert meta0["jit_misses"] > 0          # the check can see a compile
    # same seed -> identical PNGs and EXRs; another seed -> other noise
    render_sequence(scn, truth3, tmp_path / "b", seed=3, progress=False)
    render_sequence(scn, truth3, tmp_path / "c", seed=4, progress=False)
    for cam in ("left", "right"):
        for k in range(3):
            pa, pb, pc = (tmp_path / d / "images" / cam / f"{k:06d}.png" for d in "abc")
            assert pa.read_bytes() == pb.read_bytes()
            assert pa.read_bytes() != pc.read_bytes()
    # EXR read back equals the rendered radiance, bit for bit
    frames = list(iter_render(scn, truth3, tmp_path / "d", seed=3, keep_radiance=True))
    for f in frames:
        for cam, rad in zip(("left", "right"), f.radiance):
            assert np.array_equal(snr.read_exr(f.png[cam].with_suffix(".exr")), rad)
    assert max(float(f.radiance[0].max()) for f in frames) > 10.0   # not a black image
    # resumable: a second run skips everything; a lost frame is redone identically
    again = render_sequence(scn, truth3, tmp_path / "a", seed=3, progress=False)
    assert again["frames_skipped"] == 3 and again["frames_rendered"] == 0
    lost = tmp_path / "a/images/right/000002.png"
    before = lost.read_bytes()
    lost.unlink()
    redo = render_sequence(scn, truth3, tmp_path / "a", seed=3, progress=False)
    assert redo["frames_rendered"] == 1 and lost.read_bytes() == before
    labels = json.loads((tmp_path / "a/labels.json").read_text())
    assert len(labels["frames"]) == 3
    cam = json.loads((tmp_path / "a/camera.json").read_text())
    assert cam["width"] == 72 and cam["sensor"]["bit_depth"] == scn.render.sensor.bit_depth


def test_shards_render_the_sequence_byte_for_byte(tmp_path):
    """Two shards into one directory (the second first, as on another machine) give the
    PNGs, meta files and labels of one unsharded render; each shard renders its frames only
    and labels the frames on disk."""
    import json
    from pipeline.render_run import render_sequence
    from pipeline.truth import simulate_truth
    scn = small(48, 2)
    truth5 = simulate_truth(SCN, t=np.arange(5) * 0.1)
    render_sequence(scn, truth5, tmp_path / "one", seed=8, progress=False)
    b = render_sequence(scn, truth5, tmp_path / "split", seed=8, progress=False, shard=(2, 2))
    assert (b["frames_rendered"], b["frames_on_disk"], b["frames_total"]) == (2, 2, 5)
    assert sorted(p.name for p in (tmp_path / "split/images/left").glob("*.png")) == [
        "000001.png", "000003.png"]
    lab = json.loads((tmp_path / "split/labels.json").read_text())
    assert [f["frame"] for f in lab["frames"]] == [1, 3]
    a = render_sequence(scn, truth5, tmp_path / "split", seed=8, progress=False, shard=(1, 2))
    assert (a["frames_rendered"], a["frames_skipped"], a["frames_on_disk"]) == (3, 0, 5)
    for sub in ("images/left", "images/right", "images/meta"):
        names = sorted(p.name for p in (tmp_path / "one" / sub).iterdir())
        assert len(names) == (5 if sub.endswith("meta") else 10)      # PNG and EXR
        assert names == sorted(p.name for p in (tmp_path / "split" / sub).iterdir())
        for n in names:
            one, split = (tmp_path / d / sub / n for d in ("one", "split"))
            if sub.endswith("meta"):   # wall time and compiles differ, nothing else
                m1, m2 = (json.loads(f.read_text()) for f in (one, split))
                for m in (m1, m2):
                    m.pop("render_s"), m.pop("jit_misses")
                assert m1 == m2 and set(m1) == {"frame", "t_s", "exposure_s"}
            else:
                assert one.read_bytes() == split.read_bytes(), (sub, n)
    assert (json.loads((tmp_path / "split/labels.json").read_text())
            == json.loads((tmp_path / "one/labels.json").read_text()))


def test_a_longer_run_renders_only_the_frames_past_the_old_end(tmp_path):
    """run.duration_s is not in the images: the truth of a 5-frame run, integrated to its
    own end, renders the 3 frames of a 3-frame run byte for byte, so extending a sequence
    renders frames 3 and 4 only and equals one 5-frame render."""
    from pipeline.render_run import render_sequence
    from pipeline.truth import simulate_truth
    scn = small(48, 2)
    short, long_ = (simulate_truth(SCN, t=np.arange(n) * 0.1) for n in (3, 5))
    render_sequence(scn, long_, tmp_path / "one", seed=8, progress=False)
    render_sequence(scn, short, tmp_path / "ext", seed=8, progress=False)
    b = render_sequence(scn, long_, tmp_path / "ext", seed=8, progress=False)
    assert (b["frames_rendered"], b["frames_skipped"]) == (2, 3)
    for cam in ("left", "right"):
        for k in range(5):
            one, ext = (tmp_path / d / "images" / cam / f"{k:06d}.png" for d in ("one", "ext"))
            assert one.read_bytes() == ext.read_bytes(), (cam, k)


def test_a_window_then_the_rest_renders_the_sequence_byte_for_byte(tmp_path):
    """A render from t = 0.3 s draws frames 3 and 4 only and labels those; a later render
    without a start fills in frames 0-2, and the directory equals one render's."""
    import json
    from pipeline.render_run import render_sequence
    from pipeline.truth import simulate_truth
    scn = small(48, 2)
    truth5 = simulate_truth(SCN, t=np.arange(5) * 0.1)
    render_sequence(scn, truth5, tmp_path / "one", seed=8, progress=False)
    w = render_sequence(scn, truth5, tmp_path / "win", seed=8, progress=False, start_s=0.3)
    assert (w["frames_rendered"], w["frames_on_disk"], w["start_s"]) == (2, 2, 0.3)
    assert sorted(p.name for p in (tmp_path / "win/images/left").glob("*.png")) == [
        "000003.png", "000004.png"]
    lab = json.loads((tmp_path / "win/labels.json").read_text())
    assert [f["frame"] for f in lab["frames"]] == [3, 4]
    rest = render_sequence(scn, truth5, tmp_path / "win", seed=8, progress=False)
    assert (rest["frames_rendered"], rest["frames_skipped"]) == (3, 2)
    for cam in ("left", "right"):
        for k in range(5):
            one, win = (tmp_path / d / "images" / cam / f"{k:06d}.png" for d in ("one", "win"))
            assert one.read_bytes() == win.read_bytes(), (cam, k)
    assert (json.loads((tmp_path / "win/labels.json").read_text())
            == json.loads((tmp_path / "one/labels.json").read_text()))


def test_render_start_is_checked():
    """--start: inside the run, and only from the first frame with auto-exposure."""
    from pipeline.render_run import check_start, wanted
    check_start(0.0, SCN)
    check_start(SCN.run.duration_s, SCN)
    for bad in (-0.1, SCN.run.duration_s + 1.0):
        with pytest.raises(ValueError, match="0 <= start <= run.duration_s"):
            check_start(bad, SCN)
    ae = SCN.with_overrides(**{"render.sensor.auto_exposure": True})
    check_start(0.0, ae)
    with pytest.raises(ValueError, match="render.sensor.auto_exposure"):
        check_start(0.5, ae)
    t = np.arange(7) * 0.1                      # 0.30000000000000004 is frame 3's time
    assert [k for k in range(7) if wanted(k, t[k], (1, 2), 0.3)] == [4, 6]
    assert [k for k in range(7) if wanted(k, t[k], (1, 1), 0.3)] == [3, 4, 5, 6]


def test_shard_spec_and_auto_exposure_are_checked():
    from pipeline.render_run import check_shard, in_shard
    check_shard((3, 3), SCN)
    for bad in ((0, 2), (3, 2), (1, 0)):
        with pytest.raises(ValueError, match="1 <= K <= N"):
            check_shard(bad, SCN)
    ae = SCN.with_overrides(**{"render.sensor.auto_exposure": True})
    check_shard((1, 1), ae)                     # one process: the exposure chain is kept
    with pytest.raises(ValueError, match="render.sensor.auto_exposure"):
        check_shard((1, 2), ae)
    assert [k for k in range(7) if in_shard(k, (2, 3))] == [1, 4]


def test_rendered_flat_field_png_follows_the_sensor_model(tmp_path):
    """A Lambertian plane lit head-on by the sun renders L = ρ E_sun / π exactly; its PNG's
    mean and variance are the shot + read noise prediction."""
    from pipeline import sensor as snr
    from pipeline.render import load_scene, render_pair, render_rig
    from scenes import materials
    scn = small(128, 4)
    rig = render_rig(scn)
    rho = 0.5
    content = materials.lights(None)
    content["sun"]["to_world"] = materials.sun_to_world([0.0, 0.0, -1.0])   # from behind
    content["plane"] = {"type": "rectangle", "to_world": materials.homogeneous(
        np.diag([20.0, 20.0, -1.0]) @ np.diag([1.0, -1.0, 1.0]), [0.0, 0.0, 6.0]),
        "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [rho] * 3}}}
    left, _ = render_pair(load_scene(content, rig, scn.render), seed=0, spp=4)
    L_expected = rho * materials.SOLAR_IRRADIANCE_W_M2 / np.pi      # 216.6 W/(m^2 sr)
    assert np.abs(left - L_expected).max() < 1e-3 * L_expected
    s = scn.render.sensor
    dn = snr.digitise(left, s, scn.camera.focal_length_mm, scn.camera.pixel_size_um,
                      s.exposure_s, np.random.default_rng(11))
    snr.write_png(tmp_path / "flat.png", dn, s.bit_depth)
    back = snr.read_png(tmp_path / "flat.png", s.bit_depth).astype(float)
    mu_e = L_expected * snr.electrons_per_radiance(s, scn.camera.focal_length_mm,
                                                   scn.camera.pixel_size_um, s.exposure_s)
    assert 1000.0 < mu_e < 0.8 * s.full_well_e          # unsaturated, well exposed
    mean_pred, var_pred = snr.predicted_dn_stats(mu_e, s)
    n = back.size
    assert abs(back.mean() - mean_pred) < 4.0 * np.sqrt(var_pred / n) + 0.01
    assert abs(back.var(ddof=1) / var_pred - 1.0) < 4.0 * np.sqrt(2.0 / n)


@pytest.mark.parametrize("model", ["directional", "envmap"])
def test_sun_plus_earth_passes_equal_one_pass_with_both(truth3, model):
    """The two-pass render (sun, then Earth) is the one-pass image with both emitters
    on, without its emitter-selection noise: image means agree to 1.5 %."""
    from pipeline.render import render_pair
    scn = small(48, 64, **{"render.earthshine_model": model, "render.earthshine_spp": 64})
    r = _renderer(scn)
    # Earth on the camera side too, so both light what the cameras see
    earth = np.array([0.5, 0.3, -0.8]) / np.linalg.norm([0.5, 0.3, -0.8])
    light = r.light_for(truth3.sun_cam[0], earth, eclipse=False)
    r.set_frame(truth3.R_cam_from_body[0], truth3.p_com_cam[0], light)
    two = r.render(seed=4)
    r._set_emitters(sun=False, earth=True)
    earth_only = render_pair(r.scene, seed=5, spp=64)
    assert earth_only[0].mean() > 0.05 * two[0].mean()   # the Earth's share is visible
    r._set_emitters(sun=True, earth=True)             # both on, one pass, 4x the samples
    one = render_pair(r.scene, seed=9, spp=256)
    for a, b in zip(two, one):
        assert abs(a.mean() / b.mean() - 1.0) < 0.015


def test_moving_cameras_in_body_renders_what_moving_the_target_in_cam_did(tmp_path, truth3):
    """The renderer's world is the body frame (static meshes, sensors and sun moved per
    frame); the earlier design moved the vertices into cam.  Same frame both ways: image
    means agree to 1 % and the lit-pixel masks on 98 % of pixels; the meshes stay in body."""
    from pipeline.render import TargetRenderer, load_scene, render_pair
    from scenes import materials
    scn = small(64, 64, **{"environment.earthshine": False})
    r = TargetRenderer(scn)
    files = r.model.export_materials(tmp_path)
    content = materials.target_shapes(files)
    content.update(materials.lights(None))
    cam_scene = load_scene(content, r.rig, scn.render)        # world = cam
    p = r.mi.traverse(cam_scene)
    for k in (0, 2):
        R, t = truth3.R_cam_from_body[k], truth3.p_com_cam[k]
        r.set_frame(R, t, r.light_for(truth3.sun_cam[k], truth3.earth_cam[k], False))
        new = r.render(seed=7)
        for name, mesh in r.model.by_material().items():
            V_cam = (np.asarray(mesh.vertices) @ R.T + t).astype(np.float32)
            p[f"target_{name}.vertex_positions"] = r.mi.Float(V_cam.ravel())
            # the body-frame scene's meshes were never moved [m]
            V_mi = np.array(r.params[f"target_{name}.vertex_positions"]).reshape(-1, 3)
            assert np.abs(V_mi - np.asarray(mesh.vertices)).max() < 1e-6
        p["sun.to_world"] = r.mi.AffineTransform4f(materials.sun_to_world(truth3.sun_cam[k]))
        p.update()
        old = render_pair(cam_scene, seed=8, spp=64)
        for a, b in zip(new, old):
            assert b.mean() > 20.0                             # a lit target in view
            assert abs(a.mean() / b.mean() - 1.0) < 0.01
            lit_a, lit_b = a.mean(axis=2) > 20.0, b.mean(axis=2) > 20.0
            assert (lit_a == lit_b).mean() > 0.98


@pytest.mark.parametrize("sampler", ["stratified", "multijitter"])
def test_jittered_strata_cut_edge_noise_without_bias(sampler):
    """A sunlit plate's straight edge across the view: per edge pixel the coverage estimate
    of ``sampler`` at 16 spp scatters well under the independent sampler's (which is
    binomial, sqrt(c(1-c)/16)), and the image mean is the same (no bias)."""
    from pipeline.render import load_scene, render_pair, render_rig
    from scenes import materials
    out = {}
    for name in ("independent", sampler):
        scn = small(64, 16, **{"render.sampler": name})
        content = materials.lights(None)
        content["sun"]["to_world"] = materials.sun_to_world([0.0, 0.0, -1.0])
        tilt = np.deg2rad(17.0)                     # an edge not aligned with the pixels
        Rz = np.array([[np.cos(tilt), -np.sin(tilt), 0.0], [np.sin(tilt), np.cos(tilt), 0.0],
                       [0.0, 0.0, 1.0]])
        content["plate"] = {"type": "rectangle", "to_world": materials.homogeneous(
            Rz @ np.diag([1.0, 1.0, -1.0]), [1.0, 0.1, 6.0]),   # one edge crosses the view
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5] * 3}}}
        scene = load_scene(content, render_rig(scn), scn.render)
        imgs = [render_pair(scene, seed=s)[0].mean(axis=2) for s in (1, 2, 3, 4)]
        out[name] = np.array(imgs)
    L = 0.5 * materials.SOLAR_IRRADIANCE_W_M2 / np.pi
    mean = out["independent"].mean(axis=0) / L                      # coverage per pixel
    edge = (mean > 0.15) & (mean < 0.85)
    assert edge.sum() > 40                                           # the edge is in view
    sd = {k: np.sqrt(v.var(axis=0, ddof=1)[edge].mean()) / L for k, v in out.items()}
    binomial = np.sqrt((mean * (1 - mean))[edge].mean() / 16)
    assert abs(sd["independent"] / binomial - 1.0) < 0.25
    assert sd[sampler] < 0.6 * sd["independent"]
    m_ind, m_s = out["independent"].mean(), out[sampler].mean()
    assert abs(m_s / m_ind - 1.0) < 0.01


@pytest.mark.parametrize("sampler", ["stratified", "multijitter"])
def test_sample_count_rule_is_mitsubas(sampler):
    """render.sampler's count check accepts exactly the counts Mitsuba keeps as given
    (it rounds the others up, with a warning)."""
    from pydantic import ValidationError
    from pipeline.render import mitsuba
    from scenes.config import RenderConfig
    mi, _ = mitsuba()
    for n in range(1, 41):
        kept = mi.load_dict({"type": sampler, "sample_count": n}).sample_count() == n
        try:
            RenderConfig(sampler=sampler, spp=n, earthshine_spp=1)
            accepted = True
        except ValidationError:
            accepted = False
        assert accepted == kept, (sampler, n)


def test_bench_renders_with_the_sampler_it_names():
    """``satpose bench``'s sampler row renders with the other sampler, not the scenario's."""
    from pipeline.bench import bench_render
    a = bench_render(SCN, resolution=32, spp=4, pairs=2)
    b = bench_render(SCN, resolution=32, spp=4, pairs=2, sampler="multijitter")
    assert (a["sampler"], b["sampler"]) == ("independent", "multijitter")
    assert a["pair_s"] > 0.0 and b["pair_s"] > 0.0
    assert b["kernels_compiled_after_first_pair"] == 0
