"""Sensor model: radiometric chain, flat-field statistics, saturation, seeds, AE, files."""

import numpy as np
import pytest

from pipeline import sensor as snr
from scenes.config import SensorConfig

CFG = SensorConfig()          # f/8 (3.125 mm at 25 mm), QE 0.6, 20 ke- well, 5 e- read, 12 bit
F_MM, PIX_UM = 25.0, 3.2


def test_radiometric_chain_by_hand():
    # L = 100 W/(m^2 sr), N = 8: E = pi L / (4 N^2) = 1.22718 W/m^2;
    # P = E (3.2 um)^2 = 1.25664e-11 W; h c / 550 nm = 3.61171e-19 J -> 3.47935e7 photons/s;
    # x 2e-4 s x QE 0.6 = 4175.2 e-
    e = snr.electrons_per_radiance(CFG, F_MM, PIX_UM, 2e-4) * 100.0
    assert abs(e - 4175.2) < 0.5


@pytest.mark.parametrize("mu_e", [200.0, 5000.0, 15000.0])
def test_png_flat_field_matches_shot_plus_read_noise(tmp_path, mu_e):
    L = mu_e / snr.electrons_per_radiance(CFG, F_MM, PIX_UM, CFG.exposure_s)
    rad = np.full((256, 256, 3), L, dtype=np.float32)
    dn = snr.digitise(rad, CFG, F_MM, PIX_UM, CFG.exposure_s, np.random.default_rng(7))
    snr.write_png(tmp_path / "flat.png", dn, CFG.bit_depth)
    back = snr.read_png(tmp_path / "flat.png", CFG.bit_depth).astype(float)
    assert np.array_equal(back, dn)
    mean_pred, var_pred = snr.predicted_dn_stats(mu_e, CFG)
    n = back.size
    # float32 radiance: relative error 1e-7 on mu; mean's sampling std sqrt(var/n)
    assert abs(back.mean() - mean_pred) < 4.0 * np.sqrt(var_pred / n) + 0.01
    # sample variance: relative std sqrt(2/n) = 0.55 %; allow 4 sigma
    assert abs(back.var(ddof=1) / var_pred - 1.0) < 4.0 * np.sqrt(2.0 / n)


def test_saturation_and_black_level():
    rad = np.zeros((32, 32))
    rad[:16] = 1e6
    dn = snr.digitise(rad, CFG, F_MM, PIX_UM, CFG.exposure_s, np.random.default_rng(0))
    assert (dn[:16] == 2**12 - 1).all()
    # black half: only read noise, 5 e- = 1 DN at g = 4.88 e-/DN, clipped at 0
    assert dn[16:].max() <= 6 and dn[16:].mean() < 1.0


def test_same_seed_same_image_other_seed_other_image():
    rad = np.full((64, 64), 50.0)
    a = snr.digitise(rad, CFG, F_MM, PIX_UM, 2e-4, np.random.default_rng(3))
    b = snr.digitise(rad, CFG, F_MM, PIX_UM, 2e-4, np.random.default_rng(3))
    c = snr.digitise(rad, CFG, F_MM, PIX_UM, 2e-4, np.random.default_rng(4))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_psf_keeps_energy_and_spreads_a_point():
    cfg = SensorConfig(psf_sigma_px=1.5)
    rad = np.zeros((41, 41))
    rad[20, 20] = 1000.0
    mu0 = snr.mean_electrons(rad, CFG, F_MM, PIX_UM, 2e-4)
    mu = snr.mean_electrons(rad, cfg, F_MM, PIX_UM, 2e-4)
    assert abs(mu.sum() / mu0.sum() - 1.0) < 1e-3
    # second moment of the blurred point = sigma^2 (to 5 %)
    y, x = np.mgrid[:41, :41]
    var_x = (mu * (x - 20) ** 2).sum() / mu.sum()
    assert abs(var_x / 1.5**2 - 1.0) < 0.05


def test_auto_exposure_drives_the_percentile_to_the_target():
    cfg = SensorConfig(auto_exposure=True, exposure_s=1e-5, read_noise_e=0.0)
    ae = snr.AutoExposure(cfg)
    rad = np.zeros((64, 64))
    rad[16:48, 16:48] = 100.0                  # a lit target on black space
    exposure = cfg.exposure_s
    rng = np.random.default_rng(1)
    for _ in range(6):
        dn = snr.digitise(rad, cfg, F_MM, PIX_UM, exposure, rng)
        exposure = ae.next(dn, exposure)
    dn = snr.digitise(rad, cfg, F_MM, PIX_UM, exposure, rng)
    level = np.percentile(dn[dn > 0.02 * 4095], 99) / 4095
    assert abs(level - cfg.auto_exposure_target) < 0.03


def test_highlight_metering_keeps_the_cap_until_a_face_clips():
    # target near 1 with a clipped step: the fixed exposure (the cap) while nothing clips,
    # halving while the 99th percentile is at full scale, then at most ~1 % clipped
    cfg = SensorConfig(auto_exposure=True, exposure_s=2e-4, exposure_max_s=2e-4,
                       auto_exposure_target=0.9, auto_exposure_clipped_step=0.5,
                       read_noise_e=0.0)
    ae = snr.AutoExposure(cfg)
    rng = np.random.default_rng(2)
    full = 4095
    rad = np.zeros((64, 64))
    rad[8:56, 8:56] = 200.0                    # a dim target: 99th percentile well below
    exposure = cfg.exposure_s
    dn = snr.digitise(rad, cfg, F_MM, PIX_UM, exposure, rng)
    assert np.percentile(dn[dn > 0.02 * full], 99) < 0.8 * full
    assert ae.next(dn, exposure) == cfg.exposure_max_s
    rad[8:40, 8:40] = 1e4                      # a face turns to the sun: 44 % of it clips
    exposures, clipped = [], []
    for _ in range(12):
        dn = snr.digitise(rad, cfg, F_MM, PIX_UM, exposure, rng)
        clipped.append(np.mean(dn[dn > 0.02 * full] >= full))
        exposures.append(exposure)
        exposure = ae.next(dn, exposure)
    assert clipped[0] > 0.4
    assert exposures[1] == 0.5 * exposures[0] and exposures[2] == 0.25 * exposures[0]
    assert max(clipped[-3:]) <= 0.011
    level = np.percentile(dn[dn > 0.02 * full], 99) / full
    assert abs(level - 0.9) < 0.03


def test_clipped_step_unset_is_the_plain_rule():
    # without the step a clipped percentile reads as full scale: exposure x target
    cfg = SensorConfig(auto_exposure=True, exposure_s=1e-4, read_noise_e=0.0,
                       auto_exposure_target=0.7)
    dn = np.full((16, 16), 4095, dtype=np.uint16)
    assert snr.AutoExposure(cfg).next(dn, 1e-4) == pytest.approx(1e-4 * 0.7)
    stepped = cfg.model_copy(update={"auto_exposure_clipped_step": 0.25})
    assert snr.AutoExposure(stepped).next(dn, 1e-4) == pytest.approx(1e-4 * 0.25)


def test_eight_bit_png_is_eight_bit(tmp_path):
    cfg = SensorConfig(bit_depth=8)
    dn = snr.digitise(np.full((8, 8), 30.0), cfg, F_MM, PIX_UM, 2e-4, np.random.default_rng(0))
    snr.write_png(tmp_path / "a.png", dn, 8)
    import cv2
    img = cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and np.array_equal(img, dn)


def test_exr_round_trip_is_exact(tmp_path):
    rad = np.random.default_rng(0).random((16, 24, 3)).astype(np.float32) * 300.0
    snr.write_exr(tmp_path / "a.exr", rad)
    assert np.array_equal(snr.read_exr(tmp_path / "a.exr"), rad)
