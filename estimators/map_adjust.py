"""Bundle adjustment of the rigid map (beyond the paper): the keyframes' poses and the
mapped points' feat0 coordinates, jointly, from the stereo points the keyframes saw.

Why ("rigid" mode, notes §25): a point is mapped with the filter's attitude at its sample
times (eqs. 4-5 with the UKF's pose), so its coordinates keep that pose's error for good,
and once Σf,0's first points are out of view the map frame drifts with the filters' errors.
A loop closure (``FeatureFrameTracker.close_loop``) finds the same corners under old and new
ids a revolution later; drawn together as twins, the two generations tie the ends of the
loop, and a least-squares adjustment of every keyframe's pose and every point spreads the
loop's error over the poses that made it, as a pose graph does, instead of keeping the
first revolution's drift in the old map.  With the true mapping attitudes (a diagnostic
only) the UKF's attitude error on the 150 s 512² set falls to 0.1-0.3° from 0.5-1.7°: the
map, not the filters, holds most of the error.

The problem: keyframe k saw point j at p_jk (3,) [m, cam] with covariance C_jk (3, 3) [m²];
the model is p_jk = R_k X_j + o_k (R_k = R_cam_from_feat0 of keyframe k, o_k the feat0
origin in cam [m], X_j (3,) [m, feat0]).  Minimise Σ ρ(e_jkᵀ W_jk e_jk) + Σ ρ(|X_a −
X_b|² / σ_ab²) over the twins (a, b), e_jk = R_k X_j + o_k − p_jk, W_jk = (C_jk + floor²
I)⁻¹, with a Huber ρ on the Mahalanobis distance (iteratively reweighted: weight min(1,
√(gate / d²))) so that a false match or a false twin pulls with a bounded force.  The first
keyframe is held (it defines Σf,0, eq. 4: the gauge).  Levenberg-Marquardt with the rotation
perturbed on the left, R_k ← exp([δθ_k×]) R_k (δθ in cam axes): ∂e/∂δθ_k = −[(R_k X_j)×],
∂e/∂o_k = I, ∂e/∂X_j = R_k.  The normal equations are sparse (a keyframe touches the points
it saw); SuperLU with the minimum-degree ordering of Hᵀ + H and diagonal pivots (H is
positive definite) solves them.

The covariance of a keyframe's rotation against the gauge (the map frame's drift a fit in
that keyframe's points measures in) is the matching 3 × 3 block of the inverse normal matrix
at the solution; it is returned in feat0 axes (δ = R_kᵀ δθ_k) for the keyframes asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial.transform import Rotation

from estimators.rotations import skew


@dataclass(frozen=True)
class Keyframe:
    """What one keyframe saw and where the map had it.

    ids : (N,) int — point ids (as the tracker named them then); p_cam : (N, 3) [m, cam];
    cov_cam : (N, 3, 3) [m²]; R_cam_from_feat0 : (3, 3); origin_cam : (3,) [m] the feat0
    origin in cam; t : [s].
    """

    t: float
    ids: np.ndarray
    p_cam: np.ndarray
    cov_cam: np.ndarray
    R_cam_from_feat0: np.ndarray
    origin_cam: np.ndarray


@dataclass(frozen=True)
class Adjustment:
    """The result of :func:`bundle_adjust`.

    R_cam_from_feat0 : (K, 3, 3), origin_cam : (K, 3) [m] the keyframes' adjusted poses (a
    keyframe left out, :func:`_constrained`, keeps its own); X_feat0 : dict id -> (3,) [m]
    the adjusted points (the points left out are not in it); cov_rot_feat0 : dict keyframe
    index -> (3, 3) [rad², feat0 axes] the rotation's covariance against the held first
    keyframe; iterations : Levenberg-Marquardt steps taken; chi2_per_dof : Σ w d² over the
    observations and twins / (3 (N + T) − unknowns) at the solution (w the Huber weights);
    n_obs : observations used; n_down : residuals whose Huber weight is below one;
    n_unknowns : 6 per free keyframe + 3 per point; factor_nnz : entries of the last
    factorisation's L and U (its fill).
    """

    R_cam_from_feat0: np.ndarray
    origin_cam: np.ndarray
    X_feat0: dict[int, np.ndarray]
    cov_rot_feat0: dict[int, np.ndarray]
    iterations: int
    chi2_per_dof: float
    n_obs: int
    n_down: int
    n_unknowns: int = 0
    factor_nnz: int = 0


def _spread(P: np.ndarray) -> float:
    """RMS spread [m] of points P (N, 3) along their second principal axis."""
    return float(np.linalg.svd(P - P.mean(axis=0), compute_uv=False)[1] / np.sqrt(len(P)))


def _constrained(kk: np.ndarray, ids: np.ndarray, p: np.ndarray,
                 min_spread_m: float) -> np.ndarray:
    """Mask of the observations (keyframe kk, point ids) that a well-posed adjustment keeps:
    points seen in at least two keyframes, in keyframes (but the held first) that see at
    least four such points spread by ``min_spread_m`` RMS across their main axis (the
    rotation about it is held by that lever arm) — pruned alternately until both hold.
    Anything else has a free mode (a point seen once moves with its keyframe; a pose on
    two points turns about their line, and on three nearly in line it is barely held) that
    would make the normal equations singular."""
    use = np.ones(len(kk), bool)
    while True:
        pairs = np.unique(np.stack([ids[use], kk[use]], 1), axis=0)
        uid, n_kf = np.unique(pairs[:, 0], return_counts=True)
        ok_pt = np.isin(ids, uid[n_kf >= 2])
        ukf, n_pt = np.unique(kk[use & ok_pt], return_counts=True)
        good = [k for k, n in zip(ukf, n_pt) if n >= 4
                and _spread(p[use & ok_pt & (kk == k)]) >= min_spread_m]
        ok_kf = np.isin(kk, good) | (kk == 0)
        new = use & ok_pt & ok_kf
        if new.sum() == use.sum():
            return use
        use = new


PIVOTING = ("diagonal", "partial")


def _factor(M: sp.spmatrix, pivoting: str = "diagonal"):
    """SuperLU of the normal matrix M, symmetric positive definite, in the minimum-degree
    ordering of Mᵀ + M.  ``pivoting`` "diagonal": the diagonal as pivot (no row
    interchanges, which would undo the ordering's sparsity; not needed for a positive
    definite matrix: at 150 s, 4518 unknowns, the fill falls 4.6 M → 0.92 M and the
    factorisation 9×, notes §28); "partial": SuperLU's default threshold partial pivoting
    (the reference ``satpose bench`` times it against).  A singular M (a free mode
    ``_constrained`` did not catch) raises ValueError, as an ill-posed problem."""
    opts = ({"permc_spec": "MMD_AT_PLUS_A", "diag_pivot_thresh": 0.0,
             "options": {"SymmetricMode": True}} if pivoting == "diagonal"
            else {"permc_spec": "MMD_AT_PLUS_A"})
    try:
        return splu(M.tocsc(), **opts)
    except RuntimeError as e:                          # SuperLU: "Factor is exactly singular"
        raise ValueError(f"bundle_adjust: the normal equations are singular ({e})") from None


def bundle_adjust(keyframes: list[Keyframe], X0_feat0: dict[int, np.ndarray],
                  floor_m: float, gate: float, iterations: int = 10, tol_m: float = 1e-5,
                  cov_keyframes: list[int] | None = None,
                  min_spread_m: float = 0.05,
                  twins: list[tuple[int, int, float]] | None = None,
                  pivoting: str = "diagonal") -> Adjustment:
    """Adjust the keyframes' poses and the points seen in them (module doc).

    keyframes : ids already in the names wanted (duplicates within a keyframe removed by the
    caller); X0_feat0 : starting coordinates of every id seen (a missing id starts from its
    first observation through its keyframe's pose); floor_m : isotropic floor added to
    every observation's covariance (what the covariance does not hold: a corner's bias seen
    from another side); gate : the Huber threshold on d² (χ²(3)); stops after
    ``iterations`` steps, when no unknown moves by more than ``tol_m`` (rotations times
    1 m) or the robust cost falls by less than 1e-6 of itself; cov_keyframes : indices whose
    rotation covariance to return (the first is 0); min_spread_m : :func:`_constrained`;
    twins : (id a, id b, σ [m]) — two ids taken for one corner, a loop closure's pairs:
    a residual (X_a − X_b) / σ per axis, under the same Huber weight (a pair that is two
    neighbouring corners pulls with a bounded force; ids not in the adjustment are
    ignored); pivoting : the factorisation's (:func:`_factor`; "partial" is the slower
    reference, the same solution).
    """
    if pivoting not in PIVOTING:
        raise ValueError(f"bundle_adjust: pivoting must be one of {PIVOTING}, not {pivoting!r}")
    kk = np.concatenate([np.full(len(f.ids), k) for k, f in enumerate(keyframes)])
    ids = np.concatenate([np.asarray(f.ids, int) for f in keyframes])
    p = np.concatenate([np.asarray(f.p_cam, float).reshape(-1, 3) for f in keyframes])
    use = _constrained(kk, ids, p, min_spread_m)
    kept = np.flatnonzero(np.isin(np.arange(len(keyframes)), kk[use]) |
                          (np.arange(len(keyframes)) == 0))
    K = len(kept)
    renum = np.full(len(keyframes), -1)
    renum[kept] = np.arange(K)
    kk, ids = renum[kk[use]], ids[use]
    p = p[use]
    C = np.concatenate([np.asarray(f.cov_cam, float).reshape(-1, 3, 3)
                        for f in keyframes])[use]
    if K < 2:
        raise ValueError("bundle_adjust: no keyframe but the first sees 4 points that other "
                         "keyframes see too")
    uid, first, jj = np.unique(ids, return_index=True, return_inverse=True)
    N, J = len(kk), len(uid)
    L = np.linalg.cholesky(np.linalg.inv(C + floor_m**2 * np.eye(3)))   # W = L Lᵀ
    Lt = np.transpose(L, (0, 2, 1))                                      # whitening Lᵀ
    R = np.array([keyframes[k].R_cam_from_feat0 for k in kept], float)
    o = np.array([keyframes[k].origin_cam for k in kept], float)
    X = np.array([X0_feat0.get(int(i), R[kk[n]].T @ (p[n] - o[kk[n]]))   # or the first
                  for i, n in zip(uid, first)], float).reshape(J, 3)     # observation
    n_pose = 6 * (K - 1)
    n_unk = n_pose + 3 * J
    rows = np.repeat((3 * np.arange(N))[:, None, None] + np.arange(3)[None, :, None], 3, 2)
    free = kk > 0
    cpose = 6 * (kk - 1)
    col_th = np.repeat((cpose[:, None] + np.arange(3))[:, None, :], 3, 1)
    col_X = np.repeat((n_pose + 3 * jj[:, None] + np.arange(3))[:, None, :], 3, 1)

    col = {int(i): j for j, i in enumerate(uid)}
    tw = [(col[a], col[b], sg) for a, b, sg in (twins or []) if a in col and b in col
          and a != b]
    ta = np.array([a for a, _, _ in tw], int)
    tb = np.array([b for _, b, _ in tw], int)
    ts = np.array([sg for _, _, sg in tw], float)
    T = len(tw)

    def residuals(R, o, X):
        RX = np.einsum("nij,nj->ni", R[kk], X[jj])
        r = np.einsum("nij,nj->ni", Lt, RX + o[kk] - p)
        if T:
            r = np.vstack([r, (X[ta] - X[tb]) / ts[:, None]])
        return RX, r, np.sum(r**2, axis=1)

    def huber(d2):                      # ρ(d²): d² inside the gate, linear in d outside
        d = np.sqrt(d2)
        return float(np.sum(np.where(d2 <= gate, d2, 2.0 * np.sqrt(gate) * d - gate)))

    RX, r, d2 = residuals(R, o, X)
    cost = huber(d2)
    lam = lam_used = 1e-4
    it = 0
    lu = H = None
    for it in range(1, iterations + 1):
        w = np.minimum(1.0, np.sqrt(gate / np.maximum(d2, 1e-12)))
        s = np.sqrt(w[:N])[:, None, None]
        J_th = -np.einsum("nij,njk->nik", Lt, skew(RX)) * s
        J_o = Lt * s
        J_X = np.einsum("nij,njk->nik", Lt, R[kk]) * s
        vals = [J_th[free].ravel(), J_o[free].ravel(), J_X.ravel()]
        rr = [rows[free].ravel(), rows[free].ravel(), rows.ravel()]
        cc = [col_th[free].ravel(), col_th[free].ravel() + 3, col_X.ravel()]
        if T:                           # twins: ±I / σ on the two points, three rows each
            st = np.repeat(np.sqrt(w[N:]) / ts, 3)
            r_t = 3 * N + np.arange(3 * T)
            for pts, sign in ((ta, 1.0), (tb, -1.0)):
                vals.append(sign * st)
                rr.append(r_t)
                cc.append((n_pose + 3 * pts[:, None] + np.arange(3)).ravel())
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rr), np.concatenate(cc))),
                          shape=(3 * (N + T), n_unk))
        H = (A.T @ A).tocsc()
        g = A.T @ (r * np.sqrt(w)[:, None]).ravel()
        Hd = sp.diags(H.diagonal())
        while True:                     # Levenberg-Marquardt: a step that lowers ρ
            lu = _factor(H + lam * Hd, pivoting)
            lam_used = lam
            dx = -lu.solve(g)
            th = dx[:n_pose].reshape(K - 1, 6)
            R1 = R.copy()
            R1[1:] = Rotation.from_rotvec(th[:, :3]).as_matrix() @ R[1:]
            o1 = o.copy()
            o1[1:] += th[:, 3:]
            X1 = X + dx[n_pose:].reshape(J, 3)
            RX1, r1, d21 = residuals(R1, o1, X1)
            cost1 = huber(d21)
            if cost1 <= cost or lam > 1e8:
                break
            lam *= 10.0
        if cost1 > cost:
            break
        done = np.abs(dx).max() < tol_m or cost - cost1 <= 1e-6 * cost
        R, o, X, RX, r, d2, cost = R1, o1, X1, RX1, r1, d21, cost1
        lam = max(lam / 10.0, 1e-8)
        if done:
            break
    if lu is None or lam_used > 1e-3:   # the covariance: the last factorisation, unless
        lu = _factor(H, pivoting)                     # damped beyond 1e-3 of the diagonal
    w = np.minimum(1.0, np.sqrt(gate / np.maximum(d2, 1e-12)))
    dof = max(1, 3 * (N + T) - n_unk)
    cov: dict[int, np.ndarray] = {}
    ks = [int(k) for k in (cov_keyframes or []) if 0 <= k < len(keyframes) and renum[k] >= 0]
    if lu is not None and ks:
        E = np.zeros((n_unk, 3 * len(ks)))
        for a, k in enumerate(ks):
            if renum[k] > 0:
                E[6 * (renum[k] - 1) + np.arange(3), 3 * a + np.arange(3)] = 1.0
        S = lu.solve(E)
        for a, k in enumerate(ks):
            c = 6 * (renum[k] - 1)
            blk = np.zeros((3, 3)) if renum[k] == 0 else S[c:c + 3, 3 * a:3 * a + 3]
            blk = 0.5 * (blk + blk.T)
            cov[k] = R[renum[k]].T @ blk @ R[renum[k]]                  # cam -> feat0 axes
    R_all = np.array([f.R_cam_from_feat0 for f in keyframes], float)
    o_all = np.array([f.origin_cam for f in keyframes], float)
    R_all[kept], o_all[kept] = R, o
    return Adjustment(R_cam_from_feat0=R_all, origin_cam=o_all,
                      X_feat0={int(i): X[j].copy() for j, i in enumerate(uid)},
                      cov_rot_feat0=cov, iterations=it,
                      chi2_per_dof=float(np.sum(w * d2) / dof), n_obs=int(N),
                      n_down=int(np.sum(w < 1.0)), n_unknowns=int(n_unk),
                      factor_nnz=int(lu.L.nnz + lu.U.nnz) if lu is not None else 0)
