"""TRIAD (eq. 2) and QUEST (Shuster & Oh 1981) against scipy and the paper's six points."""

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from estimators.attitude import quest, quest_weights, triad

ATOL_RAD = 1e-9
PAPER_POINTS_BODY = np.array([[0.5, -1.0, 0.5], [0.5, -1.0, -0.5], [-0.5, -1.0, 0.5],
                              [-0.5, -1.0, -0.5], [-0.5, -1.0, 0.0], [0.0, -1.0, -0.5]])


def angle_between(Ra, Rb):
    return np.linalg.norm(Rotation.from_matrix(Ra.T @ Rb).as_rotvec())


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(3, 12),
       noise=st.sampled_from([0.0, 1e-3, 0.05]), angle=st.floats(0.0, np.pi))
def test_quest_matches_scipy_align_vectors(seed, m, noise, angle):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R_true = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    V = rng.normal(size=(m, 3))
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    W = V @ R_true.T + noise * rng.normal(size=(m, 3))
    W /= np.linalg.norm(W, axis=1, keepdims=True)
    a = rng.uniform(0.1, 1.0, m)
    R_ref, _ = Rotation.align_vectors(W, V, weights=a)
    assert angle_between(quest(W, V, a), R_ref.as_matrix()) <= ATOL_RAD


def test_quest_sequential_rotation_at_180_degrees():
    rng = np.random.default_rng(3)
    V = rng.normal(size=(6, 3))
    for axis in np.eye(3):
        R_true = Rotation.from_rotvec(np.pi * axis).as_matrix()      # γ = 0 exactly
        assert angle_between(quest(V @ R_true.T, V), R_true) <= ATOL_RAD


def test_triad_exact_on_noise_free_paper_points():
    R_cam_from_body = Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix()
    p_cam = PAPER_POINTS_BODY @ R_cam_from_body.T + [0.25, 0.0, 9.39]
    R_body_from_feat = triad(*PAPER_POINTS_BODY[:3])
    # feat0 from points 1-3: x = -z_b, y = -x_b, z = +y_b
    np.testing.assert_allclose(R_body_from_feat, [[0, -1, 0], [0, 0, 1], [-1, 0, 0]], atol=1e-15)
    assert angle_between(triad(*p_cam[:3]), R_cam_from_body @ R_body_from_feat) <= 1e-12


def test_quest_on_paper_six_points_recovers_rotation():
    R_cam_from_body = Rotation.from_rotvec([-0.4, 2.0, 0.1]).as_matrix()
    R_body_from_feat = triad(*PAPER_POINTS_BODY[:3])
    X_feat = (PAPER_POINTS_BODY[1:] - PAPER_POINTS_BODY[0]) @ R_body_from_feat   # eq. (4)
    v_ref = (PAPER_POINTS_BODY[1:] - PAPER_POINTS_BODY[0]) @ R_cam_from_body.T   # eq. (7)
    w = quest_weights(X_feat)
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-15)
    R_feat_from_cam = quest(X_feat, v_ref, w)
    assert angle_between(R_feat_from_cam.T, R_cam_from_body @ R_body_from_feat) <= ATOL_RAD


def test_quest_beats_triad_on_noisy_paper_points():
    """0.5 px-like point noise (18 mm depth is the worst axis; 5 mm isotropic here)."""
    rng = np.random.default_rng(7)
    R_body_from_feat = triad(*PAPER_POINTS_BODY[:3])
    X_feat = (PAPER_POINTS_BODY[1:] - PAPER_POINTS_BODY[0]) @ R_body_from_feat
    e_t, e_q = [], []
    for _ in range(300):
        R_cb = Rotation.random(random_state=rng).as_matrix()
        p = PAPER_POINTS_BODY @ R_cb.T + 5e-3 * rng.normal(size=(6, 3))
        R_true = R_cb @ R_body_from_feat
        e_t.append(angle_between(triad(*p[:3]), R_true))
        e_q.append(angle_between(quest(X_feat, p[1:] - p[0], quest_weights(X_feat)).T, R_true))
    rms_t, rms_q = np.sqrt(np.mean(np.square(e_t))), np.sqrt(np.mean(np.square(e_q)))
    assert rms_q < 0.8 * rms_t
    assert rms_t < np.deg2rad(1.0)
