"""Sub-pixel corner detection with a per-corner noise estimate.

Shi-Tomasi corners (``cv2.goodFeaturesToTrack``) refined by ``cv2.cornerSubPix`` inside the
bounding box of the lit target (space is dark), in OpenCV pixel coordinates: pixel centres
at integers.  Each corner carries a 1-sigma position noise from the Förstner covariance
σ_n² (Σ_w ∇I ∇Iᵀ)⁻¹ of its window, with σ_n the sensor noise measured in the image itself
(signal-dependent: σ_n² = a + b·I, fitted per image), times a gain and plus a floor
(:class:`~pipeline.frontend.config.FrontEndConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.frontend.config import REFERENCE_WIDTH_PX, FrontEndConfig

# Immerkær (1996) kernel: annihilates planes, sum of squares 36 -> |I*N| ~ 6 σ_n for noise.
_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float32)


@dataclass(frozen=True)
class Corners:
    """Corners of one image.

    uv : (N, 2) float — sub-pixel positions [px], OpenCV convention
    sigma_px : (N,) float — 1-sigma isotropic position noise [px]
    """

    uv: np.ndarray
    sigma_px: np.ndarray
    noise: tuple[float, float] = (0.0, 0.0)   # (a, b) of sigma_n^2 = a + b I (noise_model)
    ref_image: np.ndarray | None = None       # the (H, W) image the corners were refined on
    glint: np.ndarray | None = None           # its glint_mask (H, W) bool, computed once
    edge_image: np.ndarray | None = None      # the (H, W) image of the edge-junction fit
                                              # (None: ref_image; FrontEndConfig.edge_blur)

    def __len__(self) -> int:
        return len(self.uv)


def to_gray(img: np.ndarray, full_scale: float | None = None) -> np.ndarray:
    """(H, W) float32 image in [0, 1] from an 8/16-bit or float, grey or RGB(A) image.

    full_scale : the value of a saturated pixel (e.g. 4095 DN for 12-bit data stored as
    uint16, ``pipeline.sensor.read_png``); default: the dtype's maximum (1 for floats).
    """
    a = np.asarray(img)
    if full_scale is not None:
        if a.ndim == 3:
            a = a[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        return np.ascontiguousarray(a.astype(np.float32) * np.float32(1.0 / full_scale))
    if a.ndim == 3:
        a = a[..., :3].astype(np.float32)
        a = a @ np.array([0.299, 0.587, 0.114], dtype=np.float32)   # ITU-R BT.601 luma
        scale = 1.0
        if np.issubdtype(np.asarray(img).dtype, np.integer):
            scale = 1.0 / np.iinfo(np.asarray(img).dtype).max
        return np.ascontiguousarray(a * scale, dtype=np.float32)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float32) * np.float32(1.0 / np.iinfo(a.dtype).max)
    return np.ascontiguousarray(a, dtype=np.float32)


def target_roi(gray: np.ndarray, threshold: float, margin: int) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) bounding box (exclusive end) of pixels above ``threshold``, grown by
    ``margin`` px and clipped to the image; None when nothing is lit."""
    small = gray[::4, ::4] > threshold
    rows = np.flatnonzero(small.any(axis=1))
    cols = np.flatnonzero(small.any(axis=0))
    if len(rows) == 0:
        return None
    H, W = gray.shape
    y0, y1 = max(0, rows[0] * 4 - margin), min(H, rows[-1] * 4 + 4 + margin)
    x0, x1 = max(0, cols[0] * 4 - margin), min(W, cols[-1] * 4 + 4 + margin)
    return int(x0), int(y0), int(x1), int(y1)


def noise_model(gray: np.ndarray, n_bins: int = 12) -> tuple[float, float]:
    """(a, b) of the sensor noise σ_n² = a + b·I [full scale², full scale] of an image.

    Immerkær's residual |I*N| / 6 scaled by 1.4826 as a robust (median) σ per bin of local
    mean intensity; the median keeps edges (a minority in every bin) out.  Includes a
    quantisation floor so that a noiseless image still gives σ_n > 0.
    """
    res = np.abs(cv2.filter2D(gray, cv2.CV_32F, _IMMERKAER, borderType=cv2.BORDER_REFLECT))
    mean = cv2.blur(gray, (3, 3))
    r = res[1:-1:2, 1:-1:2].ravel()
    m = mean[1:-1:2, 1:-1:2].ravel()
    edges = np.quantile(m, np.linspace(0.0, 1.0, n_bins + 1))
    I, var = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (m >= lo) & (m <= hi)
        if sel.sum() < 50:
            continue
        I.append(float(np.median(m[sel])))
        var.append((1.4826 * float(np.median(r[sel])) / 6.0) ** 2)
    q_floor = (1.0 / 4095.0) ** 2 / 12.0
    if len(I) < 2:
        return q_floor, 0.0
    A = np.column_stack([np.ones(len(I)), I])
    (a, b), *_ = np.linalg.lstsq(A, np.asarray(var), rcond=None)
    return max(float(a), 0.0) + q_floor, max(float(b), 0.0)


def corner_sigma_px(gray: np.ndarray, uv: np.ndarray, half: int, noise: tuple[float, float],
                    cfg: FrontEndConfig) -> np.ndarray:
    """(N,) 1-sigma position noise [px] of corners at ``uv`` (Förstner, see module doc)."""
    n = len(uv)
    if n == 0:
        return np.zeros(0)
    P = subpix_patches(gray, uv, 2 * half + 3)
    gx = (P[:, 1:-1, 2:] - P[:, 1:-1, :-2]) * 0.5
    gy = (P[:, 2:, 1:-1] - P[:, :-2, 1:-1]) * 0.5
    sxx, sxy, syy = ((gx * gx).sum((1, 2)), (gx * gy).sum((1, 2)), (gy * gy).sum((1, 2)))
    lam_min = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
    a, b = noise
    var_n = a + b * P.mean(axis=(1, 2))
    var_f = np.where(lam_min > 1e-12, var_n / np.maximum(lam_min, 1e-12), 1e6)
    return np.sqrt(cfg.sigma_gain**2 * var_f + cfg.sigma_floor_px**2)


def subpix_patches(gray: np.ndarray, uv: np.ndarray, size: int) -> np.ndarray:
    """(N, size, size) float64 patches of ``gray`` centred on the sub-pixel points ``uv``
    (N, 2) [px]: bilinear, borders replicated (what ``cv2.getRectSubPix`` samples, in
    double precision and for all points at once)."""
    H, W = gray.shape
    o = (size - 1) / 2.0
    x = uv[:, 0] - o
    y = uv[:, 1] - o
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None, None], (y - y0)[:, None, None]
    r = np.arange(size + 1)
    cols = np.clip(x0[:, None] + r, 0, W - 1)              # (N, size + 1)
    rows = np.clip(y0[:, None] + r, 0, H - 1)
    Q = gray[rows[:, :, None], cols[:, None, :]].astype(np.float64)   # (N, size+1, size+1)
    return ((1 - fy) * ((1 - fx) * Q[:, :-1, :-1] + fx * Q[:, :-1, 1:])
            + fy * ((1 - fx) * Q[:, 1:, :-1] + fx * Q[:, 1:, 1:]))


_N_BINS = 36               # orientation histogram of _edge_lines: 5° bins


def _edge_lines(P: np.ndarray, X: np.ndarray, c: np.ndarray, half: int, band: float,
                hole: float, ang_tol: float = np.radians(20.0)
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two straight edges through a junction near each of N points, in patches.

    P : (N, 2 half + 3, 2 half + 3) float — image patches, X : (N, (2 half + 1)², 2) —
    pixel coordinates [px] of their inner pixels, c : (N, 2) — the junction estimates [px].
    The pixels of strong gradient outside a disc of radius ``hole`` around ``c`` (where the
    edges blend) vote for their gradient orientation; each of the two strongest
    orientations (at least 20 % of the strongest, the second ≥ 20° from the first) gives a
    line n·x = d from the gradient-weighted centroid of its pixels within ``band`` px of
    the line (re-centred 3 times, so that the band does not clip the edge profile on one
    side).  Returns n (N, 2, 2) unit normals, d (N, 2) [px] and ok (N, 2) bool per line.
    """
    N = len(P)
    gx = ((P[:, 1:-1, 2:] - P[:, 1:-1, :-2]) * 0.5).reshape(N, -1)
    gy = ((P[:, 2:, 1:-1] - P[:, :-2, 1:-1]) * 0.5).reshape(N, -1)
    mag = np.hypot(gx, gy)
    dist = np.hypot(X[..., 0] - c[:, :1], X[..., 1] - c[:, 1:])
    strong = (mag > 0.2 * mag.max(axis=1, keepdims=True)) & (dist > hole) & (dist <= half)
    theta = np.mod(np.arctan2(gy, gx), np.pi)             # undirected edge normal
    cos2, sin2 = np.cos(2.0 * theta), np.sin(2.0 * theta)
    xu, xv = X[..., 0], X[..., 1]
    bins = (theta * (_N_BINS / np.pi)).astype(int) % _N_BINS
    hist = np.zeros((N, _N_BINS))
    np.add.at(hist, (np.broadcast_to(np.arange(N)[:, None], bins.shape)[strong],
                     bins[strong]), mag[strong])
    hist = hist + 0.5 * (np.roll(hist, 1, axis=1) + np.roll(hist, -1, axis=1))
    peak0 = hist.max(axis=1)
    rows = np.arange(N)
    n_out, d_out = np.zeros((N, 2, 2)), np.zeros((N, 2))
    ok = np.zeros((N, 2), bool)
    for line in range(2):
        k = np.argmax(hist, axis=1)
        alive = (hist[rows, k] > 0.2 * peak0) & (peak0 > 0.0)   # a weaker edge is no arm
        phi = (k + 0.5) * np.pi / _N_BINS
        hist[rows[:, None], (k[:, None] + np.arange(-4, 5)) % _N_BINS] = 0.0   # >= 20° away
        n = np.column_stack([np.cos(phi), np.sin(phi)])
        d = np.einsum("ni,ni->n", n, c)
        for _ in range(3):
            # undirected angle between orientations, in [0, pi/2]
            dtheta = np.abs(np.mod(theta - phi[:, None] + np.pi / 2, np.pi) - np.pi / 2)
            sel = (strong & (dtheta < ang_tol)
                   & (np.abs(xu * n[:, :1] + xv * n[:, 1:] - d[:, None]) < band))
            alive &= sel.sum(axis=1) >= 4
            w = np.where(sel, mag, 0.0)
            phi_new = 0.5 * np.arctan2((w * sin2).sum(axis=1), (w * cos2).sum(axis=1))
            n_new = np.column_stack([np.cos(phi_new), np.sin(phi_new)])
            ws = np.where(alive, w.sum(axis=1), 1.0)
            centroid = np.column_stack([(w * xu).sum(axis=1), (w * xv).sum(axis=1)]) / ws[:, None]
            phi = np.where(alive, phi_new, phi)
            d = np.where(alive, np.einsum("ni,ni->n", n_new, centroid), d)
            n = np.where(alive[:, None], n_new, n)
        n_out[:, line], d_out[:, line], ok[:, line] = n, d, alive
    return n_out, d_out, ok


def edge_junctions(gray: np.ndarray, c: np.ndarray, half: int, band: float, hole: float,
                   min_angle: float = np.radians(20.0)) -> tuple[np.ndarray, np.ndarray]:
    """Junctions (L, T or X) of two straight edges near each of ``c`` (N, 2) [px] in
    ``gray`` (H, W), all points at once.

    Each corner is the intersection of the two edge lines of :func:`_edge_lines`, fitted
    away from the vertex: unlike ``cv2.cornerSubPix`` it is not pulled by the rounded,
    anti-aliased tip of an L-corner (on synthetic anti-aliased L-corners, blur σ 0.5-1 px:
    RMS 0.09-0.13 px vs 0.20-0.33 px).  Two passes (the second centred on the first
    result).  Returns (uv (N, 2) [px], ok (N,) bool); where ok is False (near the image
    border, fewer than two edges, or edges closer than ``min_angle`` [rad] to parallel)
    uv is the input point.
    """
    H, W = gray.shape
    c = np.asarray(c, np.float64).reshape(-1, 2)
    uv, ok = c.copy(), np.ones(len(c), bool)
    g = np.arange(-half, half + 1)
    grid = np.stack(np.broadcast_arrays(g[None, :], g[:, None]), axis=-1).reshape(-1, 2)
    r = np.arange(-half - 1, half + 2)
    for _ in range(2):
        u0, v0 = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        ok &= (u0 - half - 1 >= 0) & (v0 - half - 1 >= 0) & (u0 + half + 2 <= W) & (v0 + half + 2 <= H)
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            break
        u0, v0 = u0[idx], v0[idx]
        P = gray[(v0[:, None] + r)[:, :, None], (u0[:, None] + r)[:, None, :]].astype(np.float64)
        X = (grid[None, :, :] + np.column_stack([u0, v0])[:, None, :]).astype(np.float64)
        n, d, lines_ok = _edge_lines(P, X, uv[idx], half, band, hole)
        det = n[:, 0, 0] * n[:, 1, 1] - n[:, 0, 1] * n[:, 1, 0]
        good = lines_ok.all(axis=1) & (np.abs(det) >= np.sin(min_angle))
        ok[idx[~good]] = False
        gi = idx[good]
        # two lines, two unknowns: their intersection
        uv[gi] = np.linalg.solve(n[good], d[good][..., None])[..., 0]
    uv[~ok] = c[~ok]
    return uv, ok


def edge_junction(gray: np.ndarray, c: np.ndarray, half: int, band: float, hole: float,
                  min_angle: float = np.radians(20.0)) -> tuple[np.ndarray, bool]:
    """One point's :func:`edge_junctions`: (uv (2,) [px], ok)."""
    uv, ok = edge_junctions(gray, np.asarray(c, np.float64)[None], half, band, hole, min_angle)
    return uv[0], bool(ok[0])


def _refine_edges(gray: np.ndarray, uv: np.ndarray, cfg: FrontEndConfig
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) corners [px] moved to their edge junction (:func:`edge_junctions`) where one
    is found within ``cfg.edge_max_shift(W)`` of the cornerSubPix result; the others are
    kept.  Also (N,) bool: the junction disagrees with its refit in the smaller window
    (``cfg.edge_agree_px``; all False when that is None)."""
    W = gray.shape[1]
    half, band, hole = cfg.edge_windows(W)
    e, found = edge_junctions(gray, uv, half, band, hole)
    use = found & (np.hypot(*(e - uv).T) <= cfg.edge_max_shift(W))
    out = uv.copy()
    out[use] = e[use]
    bad = np.zeros(len(uv), bool)
    if cfg.edge_agree_px is not None and use.any():
        e2, found2 = edge_junctions(gray, uv[use], *cfg.edge_check_windows(W))
        bad[np.flatnonzero(use)] = found2 & (np.hypot(*(e2 - e[use]).T) > cfg.edge_agree(W))
    return out, bad


def _saturated_regions(sat: np.ndarray, cfg: FrontEndConfig, faces: bool = True
                       ) -> tuple[np.ndarray, np.ndarray | None]:
    """Two (H, W) bool masks of the saturated pixels ``sat`` (H, W) bool: those of connected
    saturated regions of at most ``cfg.glint_max_area_px`` (scaled with the image area;
    glints and render fireflies), and (``faces``, else None) those of larger ones: faces
    driven into saturation."""
    if not sat.any():
        return np.zeros(sat.shape, bool), np.zeros(sat.shape, bool) if faces else None
    max_area = cfg.glint_max_area_px * (sat.shape[1] / REFERENCE_WIDTH_PX) ** 2
    _, lab, stats, _ = cv2.connectedComponentsWithStats(sat.astype(np.uint8), connectivity=8)
    small = stats[:, cv2.CC_STAT_AREA] <= max_area
    large = ~small
    small[0] = large[0] = False                           # background label
    return small[lab], large[lab] if faces else None


def _glint_pixels(sat: np.ndarray, cfg: FrontEndConfig) -> np.ndarray:
    """(H, W) bool: the saturated pixels ``sat`` (H, W) bool that belong to a connected
    saturated region of at most ``cfg.glint_max_area_px`` (scaled with the image area)."""
    return _saturated_regions(sat, cfg, faces=False)[0]


def glint_mask(gray: np.ndarray, cfg: FrontEndConfig) -> np.ndarray:
    """(H, W) bool: saturated pixels (>= ``cfg.saturation``) of connected saturated regions
    smaller than ``cfg.glint_max_area_px`` (scaled with the image area): specular glints and
    render fireflies, not a whole face driven into saturation."""
    return _glint_pixels(gray >= cfg.saturation, cfg)


GLINT_CELL_PX = 3.0      # glint census cell at 512 px width, scaled with the width (12 px at
                         # 2048²): the front end's coarse cornerSubPix half window


def glint_cells(dn: np.ndarray, full_scale: float, cfg: FrontEndConfig) -> np.ndarray:
    """(ceil(H / c), ceil(W / c)) bool: the c × c px cells (c = ``cfg.win(GLINT_CELL_PX,
    W)``) of one raw image ``dn`` (H, W), saturated value ``full_scale`` (e.g. 4095 DN), that
    hold a glint pixel by :func:`glint_mask`'s rule (on the unblurred image).  A compact
    record of what the camera saw, for the evaluation's lighting figures."""
    return _cells(_glint_pixels(dn >= cfg.saturation * full_scale, cfg), cfg)


def _cells(px: np.ndarray, cfg: FrontEndConfig) -> np.ndarray:
    """The :func:`glint_cells` grid of an (H, W) bool pixel mask: True where a cell holds
    one of its pixels."""
    H, W = px.shape
    c = cfg.win(GLINT_CELL_PX, W)
    h, w = -(-H // c), -(-W // c)
    padded = np.zeros((h * c, w * c), bool)
    padded[:H, :W] = px
    return padded.reshape(h, c, w, c).any(axis=(1, 3))


def saturation_cells(dn: np.ndarray, full_scale: float, cfg: FrontEndConfig
                     ) -> tuple[np.ndarray, np.ndarray, float]:
    """What one raw image ``dn`` (H, W) (saturated value ``full_scale``) holds of saturated
    pixels (>= ``cfg.saturation`` of full scale), in :func:`glint_cells`' cells: the cells
    holding a glint pixel, the cells holding a pixel of a face driven into saturation (a
    saturated region larger than a glint; a corner beside one is likely measured off its
    vertex, notes §51) and the fraction of the image's pixels that are saturated."""
    sat = dn >= cfg.saturation * full_scale
    glints, faces = _saturated_regions(sat, cfg)
    return _cells(glints, cfg), _cells(faces, cfg), float(sat.mean())


def refine_corners(gray: np.ndarray, uv0: np.ndarray, cfg: FrontEndConfig,
                   noise: tuple[float, float], max_shift_px: float | None = None,
                   glint: np.ndarray | None = None, edge_gray: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine (N, 2) start pixels to sub-pixel corners at full resolution.

    ``cv2.cornerSubPix`` on ``gray`` (H, W) float32 [0, 1], then (``cfg.edge_refine``) the
    intersection of the edges that meet there (:func:`edge_junction`); returns uv (N, 2) [px], ok (N,)
    bool (stayed inside the image, moved at most ``max_shift_px`` at 512 px width, default
    ``subpix_max_shift_px``, not a glint, and with ``cfg.edge_agree_px`` set a junction
    that its refit in the smaller window confirms: :func:`_refine_edges`) and
    sigma (N,) [px] (:func:`corner_sigma_px`).  Used for fresh detections and to re-centre
    tracked points (KLT predictions) on their corner each frame.  ``glint``: the image's
    :func:`glint_mask` if already computed (``Corners.glint``), else computed here.
    ``edge_gray``: the image the edge junctions are fitted on (``Corners.edge_image``,
    :func:`edge_image`), default ``gray``.
    """
    H, W = gray.shape
    n = len(uv0)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0)
    half = cfg.subpix_half(W)
    coarse = cfg.win(cfg.subpix_half_window_px, W)       # >= half
    inside = ((uv0[:, 0] >= coarse + 1) & (uv0[:, 0] <= W - coarse - 2)
              & (uv0[:, 1] >= coarse + 1) & (uv0[:, 1] <= H - coarse - 2))
    uv = np.asarray(uv0, np.float64).copy()
    ok = inside.copy()
    if inside.any():
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
        start = uv0[inside].astype(np.float32).reshape(-1, 1, 2)
        # the start (detected at ~512 px width, or KLT) may be pixels off at full
        # resolution: converge with the scaled window, then settle with the small one
        ref = cv2.cornerSubPix(gray, start.copy(), (coarse, coarse), (-1, -1), crit)
        if half < coarse:
            ref = cv2.cornerSubPix(gray, ref, (half, half), (-1, -1), crit)
        uv[inside] = ref.reshape(-1, 2)
        moved = np.linalg.norm(uv[inside] - uv0[inside], axis=1)
        shift = cfg.subpix_max_shift_px if max_shift_px is None else max_shift_px
        ok[inside] = moved <= cfg.px(shift, W)
        if cfg.edge_refine:
            idx = np.flatnonzero(ok)
            uv[idx], bad = _refine_edges(gray if edge_gray is None else edge_gray, uv[idx], cfg)
            ok[idx[bad]] = False
    # Glints: corners of small saturated blobs are not model corners (a saturated face is
    # no glint: its corners are kept, see glint_mask)
    if ok.any():
        glint = glint_mask(gray, cfg) if glint is None else glint
        for k in np.flatnonzero(ok):
            u, v = np.clip(np.rint(uv[k]).astype(int), [half, half], [W - half - 1, H - half - 1])
            if np.mean(glint[v - half:v + half + 1, u - half:u + half + 1]) > 0.25:
                ok[k] = False
    sigma = np.full(n, np.inf)
    sigma[ok] = corner_sigma_px(gray, uv[ok], half, noise, cfg)
    return uv, ok, sigma


def detect_corners(gray: np.ndarray, cfg: FrontEndConfig,
                   noise: tuple[float, float] | None = None) -> Corners:
    """Sub-pixel corners of one (H, W) float32 image in [0, 1] (see module doc).

    Shi-Tomasi runs inside the target's bounding box on a copy downscaled to about
    ``cfg.detect_width_px`` wide and smoothed by ``cfg.detect_blur_px`` (low-sample
    renders have noisy edge pixels that otherwise make corners along every edge); the
    corners are then refined at full resolution (:func:`refine_corners`).
    """
    H, W = gray.shape
    roi = target_roi(gray, cfg.roi_threshold, margin=4 * cfg.win(cfg.subpix_half_window_px, W))
    if roi is None:
        return Corners(np.zeros((0, 2)), np.zeros(0), noise or (0.0, 0.0), gray)
    x0, y0, x1, y1 = roi
    if noise is None:
        noise = noise_model(gray[y0:y1, x0:x1])
    s = max(1, int(round(W / cfg.detect_width_px)))
    x1, y1 = x0 + (x1 - x0) // s * s, y0 + (y1 - y0) // s * s
    crop = gray[y0:y1, x0:x1]
    small = (cv2.resize(crop, ((x1 - x0) // s, (y1 - y0) // s), interpolation=cv2.INTER_AREA)
             if s > 1 else crop)
    Ws = W / s
    small = cv2.GaussianBlur(small, (0, 0), cfg.px(cfg.detect_blur_px, Ws))
    block = 2 * cfg.win(cfg.block_size_px / 2.0, Ws) + 1
    pts = cv2.goodFeaturesToTrack(small, maxCorners=cfg.max_corners,
                                  qualityLevel=cfg.quality_level,
                                  minDistance=cfg.px(cfg.min_distance_px, Ws),
                                  blockSize=block, useHarrisDetector=False)
    if pts is None:
        return Corners(np.zeros((0, 2)), np.zeros(0), noise, gray)
    # small pixel i covers full pixels i*s .. i*s+s-1: its centre is i*s + (s-1)/2
    uv0 = pts.reshape(-1, 2).astype(np.float64) * s + (s - 1) / 2.0 + [x0, y0]
    g_ref = (cv2.GaussianBlur(gray, (0, 0), cfg.refine_blur(W))
             if cfg.refine_blur_px > 0 else gray)
    glint = glint_mask(g_ref, cfg)
    g_edge = edge_image(gray, cfg)
    uv, ok, sigma = refine_corners(g_ref, uv0, cfg, noise, cfg.detect_max_shift_px, glint,
                                   g_edge)
    # two detections (strongest first) that refined onto one corner: keep the first
    keep = np.flatnonzero(ok)
    if len(keep) > 1:
        D = np.linalg.norm(uv[keep, None, :] - uv[None, keep, :], axis=2)
        dup = np.triu(D < cfg.px(cfg.detect_merge_px, W), 1).any(axis=0)
        keep = keep[~dup]
    return Corners(uv[keep], sigma[keep], noise, g_ref, glint, g_edge)


def edge_image(gray: np.ndarray, cfg: FrontEndConfig) -> np.ndarray | None:
    """The image :func:`edge_junctions` fits on: ``gray`` (H, W) smoothed by
    ``cfg.edge_blur(W)``, or None (fit on the cornerSubPix image) where that is the same
    blur."""
    W = gray.shape[1]
    s_edge = cfg.edge_blur(W)
    if s_edge == cfg.refine_blur(W):
        return None
    return cv2.GaussianBlur(gray, (0, 0), s_edge) if s_edge > 0 else gray
