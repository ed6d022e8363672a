"""Attitude determination from feature points: TRIAD (paper eq. 2) and QUEST (eqs. 6-9).

QUEST follows Shuster & Oh 1981 (the paper's ref. 22): the largest root of the
characteristic equation of Davenport's K matrix by Newton-Raphson (started at the sum of
the weights, with an iteration cap), the optimal quaternion from the adjugate formula, and
the method of sequential rotations when the attitude is close to a 180° rotation (where the
Gibbs-vector form of the solution is singular).
"""

from __future__ import annotations

import numpy as np

from estimators.rotations import skew

QUEST_MAX_ITER = 50
QUEST_TOL = 1e-14
# |γ| / ‖(γ, X)‖ is |cos(angle/2)| of the solution: below this, rotate the reference frame.
_SEQ_ROT_THRESHOLD = 0.1


def triad(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> np.ndarray:
    """R_cam_from_feat (…, 3, 3) of the frame built on three points, eq. (2).

    p1, p2, p3 : (…, 3) — the points in cam [m]; p1 is the origin, x_f runs along p1→p2,
    z_f is normal to the plane of the three points (p1p2 × p1p3), y_f = z_f × x_f.
    The columns of the result are c1, c2, c3 (the feature axes) expressed in cam, so
    ``v_cam = R @ v_feat``.  Collinear points raise ValueError.
    """
    d12 = np.asarray(p2, float) - np.asarray(p1, float)
    d13 = np.asarray(p3, float) - np.asarray(p1, float)
    c1 = d12 / np.linalg.norm(d12, axis=-1, keepdims=True)
    n = np.cross(d12, d13)
    nn = np.linalg.norm(n, axis=-1, keepdims=True)
    scale = np.linalg.norm(d12, axis=-1, keepdims=True) * np.linalg.norm(d13, axis=-1,
                                                                         keepdims=True)
    if np.any(nn <= 1e-12 * scale):
        raise ValueError("triad: the three points are collinear")
    c3 = n / nn
    c2 = np.cross(c3, c1)
    return np.stack([c1, c2, c3], axis=-1)


def quest_weights(X_feat: np.ndarray) -> np.ndarray:
    """Weights a_j (m,) of eq. (9): |X_j| / Σ|X_i| — longer baselines weigh more.

    X_feat : (m, 3) — coordinates of the non-origin points relative to the origin [m]
    """
    lengths = np.linalg.norm(np.asarray(X_feat, float), axis=1)
    return lengths / lengths.sum()


def _shuster_quest(B: np.ndarray, lam0: float) -> tuple[np.ndarray, float]:
    """Optimal (γ, X) (unnormalised Shuster quaternion) and λ_max for attitude profile B."""
    S = B + B.T
    sigma = np.trace(B)
    z = np.array([B[1, 2] - B[2, 1], B[2, 0] - B[0, 2], B[0, 1] - B[1, 0]])
    # adj(S) trace = sum of principal 2x2 minors
    kappa = (S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1] + S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]
             + S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0])
    delta = np.linalg.det(S)
    Sz = S @ z
    a = sigma**2 - kappa
    b = sigma**2 + z @ z
    c = delta + z @ Sz
    d = z @ (S @ Sz)
    lam = lam0
    for _ in range(QUEST_MAX_ITER):
        f = lam**4 - (a + b) * lam**2 - c * lam + (a * b + c * sigma - d)
        fp = 4.0 * lam**3 - 2.0 * (a + b) * lam - c
        if fp == 0.0:
            break
        step = f / fp
        lam -= step
        if abs(step) <= QUEST_TOL * max(1.0, abs(lam)):
            break
    alpha = lam**2 - sigma**2 + kappa
    beta = lam - sigma
    gamma = (lam + sigma) * alpha - delta
    X = alpha * z + beta * Sz + S @ Sz
    return np.concatenate(([gamma], X)), lam


def _R_from_shuster(qs: np.ndarray) -> np.ndarray:
    """Attitude matrix A (ref -> obs) of a Shuster quaternion [q4, q1, q2, q3] (unnormalised)."""
    qs = qs / np.linalg.norm(qs)
    w, v = qs[0], qs[1:]
    return (w * w - v @ v) * np.eye(3) + 2.0 * np.outer(v, v) - 2.0 * w * skew(v)


def quest(v_obs: np.ndarray, v_ref: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """R_obs_from_ref (3, 3) minimising ½ Σ a_j |W_j − R V_j|², eq. (8), by QUEST.

    v_obs : (m, 3) — observation vectors W_j in the obs frame (normalised here)
    v_ref : (m, 3) — reference vectors V_j in the ref frame (normalised here)
    weights : (m,) — a_j ≥ 0; None gives equal weights
    Like ``Rotation.align_vectors(v_obs, v_ref)`` it returns the rotation taking ref vectors
    to obs vectors.  Needs at least two non-parallel vector pairs.
    """
    W = np.asarray(v_obs, float)
    V = np.asarray(v_ref, float)
    if W.shape != V.shape or W.ndim != 2 or W.shape[1] != 3 or len(W) < 2:
        raise ValueError(f"quest: need matching (m>=2, 3) vector sets, got {W.shape}, {V.shape}")
    W = W / np.linalg.norm(W, axis=1, keepdims=True)
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    a = np.full(len(W), 1.0 / len(W)) if weights is None else np.asarray(weights, float)
    lam0 = a.sum()
    B = (a[:, None] * W).T @ V                       # attitude profile matrix Σ a W Vᵀ
    qs, _ = _shuster_quest(B, lam0)
    scale = lam0**3                                  # magnitude of (γ, X) for a clean solution
    if abs(qs[0]) >= _SEQ_ROT_THRESHOLD * max(np.linalg.norm(qs), 1e-6 * scale):
        return _R_from_shuster(qs)
    # Sequential rotation: solve for A' = A T_k with the reference frame turned 180° about
    # axis k (V' = T_k V, T_k = diag with -1 off axis k) and keep the solution with the
    # largest |γ| (at exactly 180° the unrotated γ and X both vanish).
    best = (abs(qs[0]), np.eye(3), qs)
    for k in range(3):
        T = -np.eye(3)
        T[k, k] = 1.0
        qk, _ = _shuster_quest(B @ T, lam0)          # B' = Σ a W (T V)ᵀ = B Tᵀ = B T
        if abs(qk[0]) > best[0]:
            best = (abs(qk[0]), T, qk)
    _, T, qbest = best
    return _R_from_shuster(qbest) @ T                # A = A' T  (T⁻¹ = T)
