"""Covariance hygiene shared by every filter: Joseph form, symmetrisation, a loud PD check."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class CovarianceError(FloatingPointError):
    """A covariance stopped being symmetric positive definite; the message names where."""


@dataclass(frozen=True)
class Innovation:
    """What one measurement update saw, so NIS costs nothing.

    y : (m,) — innovation (measurement residual before the update)
    S : (m, m) — its predicted covariance
    nis : float — yᵀ S⁻¹ y (χ² with m degrees of freedom when the filter is consistent)
    K : (n, m) — the gain applied, where the update is linear (:func:`linear_update`)
    """

    y: np.ndarray
    S: np.ndarray
    nis: float
    K: np.ndarray | None = None


def symmetrize(P: np.ndarray) -> np.ndarray:
    """½ (P + Pᵀ)."""
    return 0.5 * (P + P.T)


def check_pd(P: np.ndarray, where: str) -> np.ndarray:
    """Return P symmetrised; raise CovarianceError naming ``where`` if it is not PD."""
    P = symmetrize(P)
    if not np.all(np.isfinite(P)):
        raise CovarianceError(f"{where}: covariance has non-finite entries")
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        ev = np.linalg.eigvalsh(P)
        raise CovarianceError(f"{where}: covariance is not positive definite "
                              f"(smallest eigenvalue {ev.min():.3e})") from None
    return P


def joseph_update(P: np.ndarray, K: np.ndarray, H: np.ndarray, R_meas: np.ndarray) -> np.ndarray:
    """(I − K H) P (I − K H)ᵀ + K R Kᵀ — the update that stays PD for any gain K."""
    IKH = np.eye(P.shape[0]) - K @ H
    return symmetrize(IKH @ P @ IKH.T + K @ R_meas @ K.T)


def linear_update(P: np.ndarray, H: np.ndarray, R_meas: np.ndarray, y: np.ndarray,
                  where: str) -> tuple[np.ndarray, np.ndarray, Innovation]:
    """Kalman update of an error state: returns δx (n,), P⁺ (n, n) and the innovation.

    P : (n, n) prior; H : (m, n); R_meas : (m, m); y : (m,) innovation z − h(x̂).
    """
    S = symmetrize(H @ P @ H.T + R_meas)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise CovarianceError(f"{where}: innovation covariance is not positive "
                              f"definite") from None
    PHt = P @ H.T
    K = np.linalg.solve(L.T, np.linalg.solve(L, PHt.T)).T        # P Hᵀ S⁻¹
    w = np.linalg.solve(L, y)
    dx = K @ y
    P_new = check_pd(joseph_update(P, K, H, R_meas), where)
    return dx, P_new, Innovation(y=y, S=S, nis=float(w @ w), K=K)
