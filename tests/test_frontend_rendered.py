"""A short REAL rendered sequence (Mitsuba, 256² px, 12 frames of the paper scenario)
through the front end: ids keep their model corners, stereo matches are right, and the
triangulated points agree with the truth within their covariance (χ²).  labels.json and
the truth are read here, by the test, never by the front end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import sensor as snr
from pipeline.evaluate import load_labels
from pipeline.frontend import FrontEnd
from pipeline.render_run import render_sequence
from pipeline.truth import simulate_truth
from scenes.config import PAPER_SCENARIO, load_scenario

pytestmark = pytest.mark.render

N_FRAMES = 12
RES = 256
ASSOC_PX = 1.5          # emitted pixel -> labelled model corner [px at 256²]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    scn = load_scenario(PAPER_SCENARIO).with_overrides(
        **{"run.duration_s": (N_FRAMES - 1) / 10.0, "render.resolution_px": [RES, RES]})
    truth = simulate_truth(scn)
    out = tmp_path_factory.mktemp("fe_render")
    render_sequence(scn, truth, out, seed=5, progress=False)
    bits = scn.render.sensor.bit_depth
    pairs = [(float(truth.t[k]),
              snr.read_png(out / "images/left" / f"{k:06d}.png", bits),
              snr.read_png(out / "images/right" / f"{k:06d}.png", bits))
             for k in range(N_FRAMES)]
    camera = json.loads((out / "camera.json").read_text())
    return camera, pairs, load_labels(out / "labels.json"), truth, scn, out


def test_rendered_sequence_ids_matches_and_chi2(rendered):
    camera, pairs, lab, truth, _, _ = rendered
    fe = FrontEnd(camera, rng=np.random.default_rng(0))
    out = [fe.process(t, L, R) for t, L, R in pairs]
    id_corner, lr_wrong, switches, n_assoc, pix, chi2 = {}, 0, 0, 0, [], []
    for k, (fr, obs) in enumerate(out):
        rows = np.flatnonzero((lab.frame == k) & lab.vis_left & lab.vis_right)
        p_true = lab.p_body[rows] @ truth.R_cam_from_body[k].T + truth.p_com_cam[k]
        for n, fid in enumerate(fr.ids):
            dl = np.linalg.norm(lab.uv_left[rows] - obs.uv_left[n], axis=1)
            dr = np.linalg.norm(lab.uv_right[rows] - obs.uv_right[n], axis=1)
            if len(rows) == 0 or dl.min() > ASSOC_PX:
                continue                       # a rigid point that is not a labelled corner
            if dr.min() > ASSOC_PX and dr.argmin() == dl.argmin():
                continue                       # right corner found, but less accurately
            n_assoc += 1
            if dr.argmin() != dl.argmin():     # the right pixel sits on another corner
                lr_wrong += 1
                continue
            c = int(lab.corner[rows[dl.argmin()]])
            if id_corner.setdefault(int(fid), c) != c:
                switches += 1
            pix += [dl.min(), dr.min()]
            e = fr.p_cam[n] - p_true[dl.argmin()]
            chi2.append(float(e @ np.linalg.solve(fr.cov_cam[n], e)))
    emitted = [len(fr.ids) for fr, _ in out]
    assert all(e >= 3 for e in emitted[6:]), emitted     # after the map settles (n_confirm)
    assert n_assoc >= 10, (n_assoc, emitted)
    assert lr_wrong <= 0.01 * n_assoc, (lr_wrong, n_assoc)
    assert switches == 0
    long_lived = [i for i in id_corner if sum(i in fr.ids for fr, _ in out) >= 6]
    assert len(long_lived) >= 2, id_corner     # ids persist over half the sequence
    assert np.sqrt(np.mean(np.square(pix))) < 0.8          # px at 256²
    chi2 = np.asarray(chi2)
    # chi²(3): median 2.37; 99.9 % gate 16.27.  sigma_floor_px / lr_error_correlation are
    # calibrated on 512² renders (chi² mean 2.2-2.4, < 5 % above 7.81); 256² is coarser.
    assert np.median(chi2) < 7.81, np.round(chi2, 1)
    assert np.mean(chi2 > 16.27) < 0.2, np.round(chi2, 1)
    # every emitted point is consistent with one rigid motion: the map's own fit
    assert fe.timing.counters["map_resets"] == 0


def test_rendered_measurements_write_the_glints_of_every_image(rendered):
    """The rendered mode's pass over the images (on disk: nothing re-rendered) writes
    glints.npz: every image's saturation_cells (glints, saturated faces, bit-packed, and
    the saturated fraction), by frame and camera.  (These few early small frames may hold
    no saturated face: the face cells are checked against saturation_cells all the same.)"""
    from pipeline.frontend.config import FrontEndConfig
    from types import SimpleNamespace

    from pipeline.evaluate import near_glint
    from pipeline.frontend.detect import GLINT_CELL_PX, glint_cells, saturation_cells
    from pipeline.rendered import rendered_measurements

    camera, pairs, _, truth, scn, out = rendered
    records, timing = rendered_measurements(scn, truth, out, np.random.default_rng(0),
                                            progress=False)
    assert len(records) == N_FRAMES and timing["frames_rendered"] == 0
    assert (timing["spp"], timing["sampler"]) == (scn.render.spp, scn.render.sampler)
    full = 2.0 ** scn.render.sensor.bit_depth - 1
    with np.load(out / "glints.npz") as z:
        assert z["frames"].tolist() == list(range(N_FRAMES))
        assert z["image_shape"].tolist() == [RES, RES]
        assert int(z["cell_px"]) == FrontEndConfig().win(GLINT_CELL_PX, RES)
        assert z["saturated_fraction"].shape == (N_FRAMES, 2)
        assert z["saturated_fraction"].max() > 0.0
        n_glint = 0
        for k, (_, L, R) in enumerate(pairs):
            for j, (side, img) in enumerate((("left", L), ("right", R))):
                expect, face, frac = saturation_cells(img, full, FrontEndConfig())
                got = np.unpackbits(z[side][k], axis=-1)[:, :expect.shape[1]].astype(bool)
                np.testing.assert_array_equal(got, expect)
                got = np.unpackbits(z[f"face_{side}"][k], axis=-1)[:, :face.shape[1]]
                np.testing.assert_array_equal(got.astype(bool), face)
                assert z["saturated_fraction"][k, j] == frac
                n_glint += int(expect.sum())
    assert n_glint > 0                                # the sun glints off the target
    # the evaluation reads it back: a pixel of a glint is near one, a far corner is not
    from pipeline.frontend.detect import glint_mask, to_gray
    k = next(k for k, (_, L, _) in enumerate(pairs)
             if glint_cells(L, full, FrontEndConfig()).any())
    v, u = np.argwhere(glint_mask(to_gray(pairs[k][1], full), FrontEndConfig()))[0]
    near = near_glint(SimpleNamespace(run_dir=out),
                      [(np.array([k, k]), np.array([[u, v], [-50.0, -50.0]], float), "left")])
    assert near[0].tolist() == [True, False]
