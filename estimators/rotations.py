"""Rotation helpers: scalar-first Hamilton quaternions and DCMs named by their frames.

``q_a_from_b`` maps vectors from frame b into frame a: ``v_a = R(q_a_from_b) @ v_b`` and
``q_a_from_c = q_a_from_b ⊗ q_b_from_c``.  Every scipy conversion passes ``scalar_first``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def skew(v: np.ndarray) -> np.ndarray:
    """[v×] : (3, 3) cross-product matrix, skew(a) @ b == cross(a, b); for v (N, 3) the
    (N, 3, 3) stack of them."""
    v = np.asarray(v, float)
    if v.ndim == 1:
        x, y, z = v
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1),
                     np.stack([-y, x, o], -1)], -2)


def rotation_from_profile(M: np.ndarray) -> np.ndarray:
    """The rotation R (..., 3, 3) maximising tr(Rᵀ M) for attitude profile matrices M
    (..., 3, 3) = Σ a W Vᵀ: Wahba's problem (eq. 8) by SVD, R = U diag(1, 1, det U Vᵀ) Vᵀ
    from M = U S Vᵀ — the optimum QUEST finds, for a whole stack at once."""
    U, _, Vt = np.linalg.svd(M)
    U[..., :, 2] *= np.where(np.linalg.det(U @ Vt) < 0.0, -1.0, 1.0)[..., None]   # proper
    return U @ Vt


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q of scalar-first quaternions, (…, 4) arrays."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse for unit q), (…, 4): q_b_from_a from q_a_from_b."""
    return np.asarray(q, float) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative scalar part."""
    q = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def dcm_from_quat(q: np.ndarray) -> np.ndarray:
    """R_a_from_b (3, 3) from q_a_from_b (4,) scalar first."""
    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def quat_from_dcm(R: np.ndarray) -> np.ndarray:
    """q_a_from_b (4,) scalar first, w >= 0, from R_a_from_b (3, 3)."""
    return quat_normalize(Rotation.from_matrix(R).as_quat(scalar_first=True))


def quat_from_rotvec(phi: np.ndarray) -> np.ndarray:
    """Unit quaternion of the rotation vector phi (3,) [rad]."""
    return Rotation.from_rotvec(phi).as_quat(scalar_first=True)


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of the unit quaternion q."""
    return Rotation.from_quat(q, scalar_first=True).as_rotvec()


def attitude_error(q_est_a_from_b: np.ndarray, q_true_a_from_b: np.ndarray) -> np.ndarray:
    """Error rotation vector (3,) [rad] of an estimate of q_a_from_b, in frame-a axes.

    R_est = R(δ) R_true, i.e. δ = rotvec(q_est ⊗ q_true⁻¹); for q_tgt_from_eci this is the
    small-angle error resolved in the target axes.
    """
    return rotvec_from_quat(quat_mul(q_est_a_from_b, quat_conj(q_true_a_from_b)))
