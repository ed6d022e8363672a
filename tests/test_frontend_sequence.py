"""A short synthetic stereo sequence through the whole front end (512² px, paper motion):
ids keep their corners, matches are right, points agree with truth within their
covariance; and the front end is built without truth."""

from __future__ import annotations

import builtins
import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.frontend import FrontEnd, FrontEndConfig
from pipeline.frontend.synthetic_images import (BoxModel, digitise, render_view,
                                                true_corner_pixels)
from pipeline.rig import StereoRig
from pipeline.truth import simulate_truth
from scenes.config import PAPER_SCENARIO, load_scenario

N_FRAMES = 16
MODEL = BoxModel(half_m=0.5, frame_half_m=0.38, bar_m=0.08, height_m=0.08)
TILT = Rotation.from_rotvec([0.5, 0.3, 0.1]).as_matrix()   # show three faces
ASSOC_PX = 1.5


@pytest.fixture(scope="module")
def sequence():
    scn = load_scenario(PAPER_SCENARIO).with_overrides(
        **{"run.duration_s": (N_FRAMES - 1) / 10.0})
    tr = simulate_truth(scn)
    rig = StereoRig.from_config(scn.camera, resolution_px=(512, 512))
    rng = np.random.default_rng(1)
    frames = []
    for k in range(N_FRAMES):
        R = TILT @ tr.R_cam_from_body[k]
        p = tr.p_com_cam[k]
        L = digitise(render_view(MODEL, rig, R, p, tr.sun_cam[k], "left"), rng)
        Rr = digitise(render_view(MODEL, rig, R, p, tr.sun_cam[k], "right"), rng)
        frames.append((float(tr.t[k]), L, Rr, true_corner_pixels(MODEL, rig, R, p)))
    return rig, frames


def _run(rig, frames):
    fe = FrontEnd(rig.to_json(), FrontEndConfig())
    return fe, [fe.process(t, L, R) for t, L, R, _ in frames]


def test_ids_matches_and_points_agree_with_truth(sequence):
    rig, frames = sequence
    fe, out = _run(rig, frames)
    id_corner, lr_wrong, switches, unlabelled, total = {}, 0, 0, 0, 0
    pix, chi2 = [], []
    for (_, _, _, T), (fr, obs) in zip(frames, out):
        vis = np.flatnonzero(T["visible"])
        for n, fid in enumerate(fr.ids):
            total += 1
            dl = np.linalg.norm(T["uv_left"][vis] - obs.uv_left[n], axis=1)
            dr = np.linalg.norm(T["uv_right"][vis] - obs.uv_right[n], axis=1)
            if dl.min() > ASSOC_PX or dr.min() > ASSOC_PX:
                unlabelled += 1
                continue
            cl, cr = vis[dl.argmin()], vis[dr.argmin()]
            if cl != cr:
                lr_wrong += 1
                continue
            if id_corner.setdefault(int(fid), cl) != cl:
                switches += 1
            pix += [obs.uv_left[n] - T["uv_left"][cl], obs.uv_right[n] - T["uv_right"][cl]]
            e = fr.p_cam[n] - T["p_cam"][cl]
            chi2.append(float(e @ np.linalg.solve(fr.cov_cam[n], e)))
    emitted = [len(fr.ids) for fr, _ in out]
    assert total >= 40, emitted
    assert sum(e >= 3 for e in emitted) >= 8, emitted
    # start-up: one rigid check (n_confirm_startup = 1) -> points from frame 2 on (gap <= 2)
    assert emitted[1] == 0 and all(e >= 3 for e in emitted[2:5]), emitted
    assert lr_wrong == 0
    assert switches == 0
    assert unlabelled <= 0.25 * total            # junctions of occluding edges, not model corners
    pix = np.asarray(pix)
    assert np.sqrt(np.mean(np.sum(pix**2, axis=1))) < 0.45          # px, 512² image
    chi2 = np.asarray(chi2)
    # E chi²(3) = 3 when the covariance is right; sigma_floor_px is the model error measured
    # on real renders (chi² mean 4.1 at 1024²), so these ideal images, whose corners the
    # edge-junction fit finds to 0.40 px RMS, sit below 3 (0.97)
    assert 0.8 < chi2.mean() < 4.5
    assert np.mean(chi2 > 16.27) < 0.05          # chi²(3) 99.9 % gate
    assert any(len(set(fr.ids) & set(out[-1][0].ids)) for fr, _ in out[4:8])  # ids persist
    assert fe.timing.frames == N_FRAMES and fe.timing.total_s > 0


def test_emission_gates_reject_points(sequence):
    """The emission gates act: an NCC gate above 1, an emission χ² gate of 0 and negative
    bounds on the mean epipolar patch offset and row difference emit nothing without the
    fallback (emit_min_points = 0); with it the appearance gates leave exactly three points
    in a frame that has them (the χ² gate, a rigid-fit test, still nothing); one rigid
    check at start-up (n_confirm_startup = 1) emits from frame 2 on."""
    rig, frames = sequence
    fe = FrontEnd(rig.to_json(), replace(FrontEndConfig(), n_confirm_startup=1))
    emitted = [len(fe.process(t, L, R)[0].ids) for t, L, R, _ in frames[:5]]
    assert emitted[0] == emitted[1] == 0 and all(e >= 3 for e in emitted[2:]), emitted
    for fallback in (0, 3):
        base = replace(FrontEndConfig(), emit_min_points=fallback)
        for cfg, most in ((replace(base, emit_ncc_min=1.01), fallback),
                          (replace(base, emit_gate=0.0), 0),
                          (replace(base, emit_offset_max_px=-1.0), fallback),
                          (replace(base, emit_dv_max_px=-1.0), fallback)):
            fe = FrontEnd(rig.to_json(), cfg)
            n = [len(fe.process(t, L, R)[0].ids) for t, L, R, _ in frames[:5]]
            assert all(k in (0, most) for k in n) and (most == 0 or most in n), (cfg, n)


def test_front_end_is_built_without_truth(sequence, tmp_path, monkeypatch):
    """Identical output with labels.json absent and with a poisoned labels.json beside the
    images whose every open is refused."""
    rig, frames = sequence
    _, clean = _run(rig, frames[:8])
    (tmp_path / "labels.json").write_text(json.dumps({"frames": [{"corners": "poison"}]}))
    monkeypatch.chdir(tmp_path)
    real_open = builtins.open

    def guarded(file, *a, **k):
        if "labels" in str(file):
            raise AssertionError(f"front end opened {file}")
        return real_open(file, *a, **k)

    monkeypatch.setattr(builtins, "open", guarded)
    _, poisoned = _run(rig, frames[:8])
    for (fa, oa), (fb, ob) in zip(clean, poisoned):
        np.testing.assert_array_equal(fa.ids, fb.ids)
        np.testing.assert_array_equal(fa.p_cam, fb.p_cam)
        np.testing.assert_array_equal(oa.uv_left, ob.uv_left)
