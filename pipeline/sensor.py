"""Sensor model: scene radiance [W/(m² sr)] → electrons → digital numbers (DN).

Radiometric chain (per pixel, on-axis, lossless optics; cos⁴ fall-off is below 0.4 % over
the paper camera's ±7.5° field and is neglected):

1. focal-plane irradiance  E = L π / (4 N²)              [W/m²],  N = f / D (f-number)
2. photon rate per pixel   Φ = E A_pix λ / (h c)        [photons/s], A_pix = pitch²
3. mean signal             μ = QE Φ t_exp               [e⁻]   (then optional Gaussian PSF)
4. shot noise              n ~ Poisson(μ)               [e⁻]
5. read noise              n + 𝒩(0, σ_read²)            [e⁻]
6. full well               clip to [0, full_well]
7. ADC                     DN = round(n / g), g = full_well / (2^bits - 1)  [e⁻/DN]

The panchromatic radiance is the mean of the renderer's channels (band-integrated
radiance, see ``scenes/materials.py``) at one effective wavelength λ.  The pixel pitch is
the camera's physical one even when the renderer samples fewer pixels, so exposure and
noise levels are those of the real camera at any render resolution.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.io import RunFileError, atomic_path
from scenes.config import SensorConfig

PLANCK_J_S = 6.62607015e-34
LIGHT_SPEED_M_S = 299792458.0


def panchromatic(radiance: np.ndarray) -> np.ndarray:
    """(H, W) radiance [W/(m² sr)] from a rendered (H, W) or (H, W, C) image."""
    radiance = np.asarray(radiance, dtype=np.float64)
    return radiance.mean(axis=2) if radiance.ndim == 3 else radiance


def gain_e_per_dn(cfg: SensorConfig) -> float:
    """ADC conversion gain g [e⁻/DN]: full well maps onto the top code."""
    return cfg.full_well_e / (2 ** cfg.bit_depth - 1)


def electrons_per_radiance(cfg: SensorConfig, focal_length_mm: float, pixel_size_um: float,
                           exposure_s: float) -> float:
    """Mean electrons per unit radiance [e⁻ / (W/(m² sr))] (steps 1-3 above)."""
    N = focal_length_mm / cfg.aperture_diameter_mm
    area_m2 = (pixel_size_um * 1e-6) ** 2
    photon_j = PLANCK_J_S * LIGHT_SPEED_M_S / (cfg.wavelength_nm * 1e-9)
    return np.pi / (4.0 * N**2) * area_m2 * exposure_s / photon_j * cfg.quantum_efficiency


def mean_electrons(radiance: np.ndarray, cfg: SensorConfig, focal_length_mm: float,
                   pixel_size_um: float, exposure_s: float) -> np.ndarray:
    """(H, W) expected signal μ [e⁻] before noise, with the optional Gaussian PSF."""
    mu = panchromatic(radiance) * electrons_per_radiance(cfg, focal_length_mm, pixel_size_um,
                                                         exposure_s)
    if cfg.psf_sigma_px > 0.0:
        mu = cv2.GaussianBlur(mu, (0, 0), sigmaX=cfg.psf_sigma_px, sigmaY=cfg.psf_sigma_px,
                              borderType=cv2.BORDER_REFLECT)
    return mu


def digitise(radiance: np.ndarray, cfg: SensorConfig, focal_length_mm: float,
             pixel_size_um: float, exposure_s: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint16 DN in [0, 2^bits - 1] of one exposure (steps 1-7 above)."""
    mu = mean_electrons(radiance, cfg, focal_length_mm, pixel_size_um, exposure_s)
    e = rng.poisson(mu).astype(np.float64)
    if cfg.read_noise_e > 0.0:
        e += rng.normal(0.0, cfg.read_noise_e, size=e.shape)
    e = np.clip(e, 0.0, cfg.full_well_e)
    dn = np.rint(e / gain_e_per_dn(cfg))
    return np.clip(dn, 0, 2 ** cfg.bit_depth - 1).astype(np.uint16)


def predicted_dn_stats(mu_e: float, cfg: SensorConfig) -> tuple[float, float]:
    """Mean [DN] and variance [DN²] of an unsaturated flat field of mean μ [e⁻]:
    (μ / g, (μ + σ_read²) / g² + 1/12) — shot + read noise + quantisation."""
    g = gain_e_per_dn(cfg)
    return mu_e / g, (mu_e + cfg.read_noise_e**2) / g**2 + 1.0 / 12.0


class AutoExposure:
    """Exposure for the next frame from the last digitised one.

    The chosen percentile of the pixels that see the target (DN above 2 % of full scale)
    is driven to ``auto_exposure_target`` of full scale; a frame without such pixels
    doubles the exposure.  Where that percentile is clipped, its level is unknown and the
    exposure is multiplied by ``auto_exposure_clipped_step`` (by default the target, as if
    the level were full scale).  Exposures stay within [exposure_min_s, exposure_max_s].

    A target near 1 with a step of ~0.5 is a highlight metering: about (100 - percentile) %
    of the lit pixels clipped once settled, and with an ``exposure_max_s`` the exposure
    stays there until that percentile passes the target (notes §53).  A step above the
    target cuts less than the plain rule would.
    """

    def __init__(self, cfg: SensorConfig):
        self.cfg = cfg

    def next(self, dn: np.ndarray, exposure_s: float) -> float:
        cfg = self.cfg
        if not cfg.auto_exposure:
            return cfg.exposure_s
        full = 2 ** cfg.bit_depth - 1
        lit = dn[dn > 0.02 * full]
        if lit.size == 0:
            new = 2.0 * exposure_s
        else:
            level = np.percentile(lit, cfg.auto_exposure_percentile) / full
            if level >= 1.0 and cfg.auto_exposure_clipped_step is not None:
                new = exposure_s * cfg.auto_exposure_clipped_step
            else:
                new = exposure_s * cfg.auto_exposure_target / max(level, 1e-6)
        return float(np.clip(new, cfg.exposure_min_s, cfg.exposure_max_s))


# --- files ------------------------------------------------------------------------------
def png_shift(bit_depth: int) -> int:
    """Left shift putting a ``bit_depth`` DN in the top bits of the PNG sample."""
    return 0 if bit_depth == 8 else 16 - bit_depth


def write_png(path: str | Path, dn: np.ndarray, bit_depth: int) -> None:
    """Atomic 8-bit PNG (bit depth 8) or 16-bit PNG with the DN MSB-aligned."""
    img = dn.astype(np.uint8) if bit_depth == 8 else (dn.astype(np.uint16) << png_shift(bit_depth))
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"cv2.imwrite failed for {path}")


def read_png(path: str | Path, bit_depth: int) -> np.ndarray:
    """(H, W) uint16 DN of a PNG written by :func:`write_png`."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RunFileError(f"{path}: cannot read the image (missing, cut short or not a "
                           f"PNG); delete it and render again (a render redraws a missing "
                           f"frame)")
    return img.astype(np.uint16) >> png_shift(bit_depth)


def write_exr(path: str | Path, radiance: np.ndarray) -> None:
    """Atomic OpenEXR of linear radiance [W/(m² sr)], float32, RGB or Y channels."""
    import OpenEXR

    rad = np.ascontiguousarray(radiance, dtype=np.float32)
    channels = {"RGB": rad} if rad.ndim == 3 and rad.shape[2] == 3 else {"Y": rad.reshape(rad.shape[:2])}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))


def read_exr(path: str | Path) -> np.ndarray:
    """(H, W, 3) or (H, W) float32 radiance of an EXR written by :func:`write_exr`."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        key = "RGB" if "RGB" in ch else "Y"
        return np.array(ch[key].pixels, dtype=np.float32)
