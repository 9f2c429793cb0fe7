"""Rotational subgroup voting against known poses."""
import numpy as np
import pytest

from pointvotenet.transforms import apply, make_transform, random_rotation, rotate, rotation_angle
from pointvotenet.voting import cast_votes, vote


def _oriented_points(rng, n):
    d = rng.standard_normal((n, 3))
    normals = d / np.linalg.norm(d, axis=1, keepdims=True)
    return normals * [0.06, 0.04, 0.03], normals  # an ellipsoid-ish cloud with outward-ish normals


def test_each_correspondence_votes_through_the_true_pose():
    rng = np.random.default_rng(0)
    p, n = _oriented_points(rng, 5)
    T = make_transform(random_rotation(rng), [0.1, -0.05, 0.9])
    c = np.array([0.01, 0.0, -0.02])
    R, t = cast_votes(p, n, apply(T, p), rotate(T, n), c, 3600)
    # Among the 3600 angles, one vote per correspondence is within 0.1 degree of the truth.
    for m in range(5):
        angles = np.rad2deg(rotation_angle(R[m], T[:3, :3]))
        j = np.argmin(angles)
        assert angles[j] < 0.1
        assert np.linalg.norm(t[m, j] - apply(T, c[None])[0]) < 1e-3
    # Every vote puts the centroid at the same distance from its scene point as in the model.
    assert np.allclose(np.linalg.norm(t - apply(T, p)[:, None], axis=2), np.linalg.norm(c - p, axis=1)[:, None])


def test_voting_recovers_the_pose_with_70_percent_outliers():
    rng = np.random.default_rng(1)
    inliers, outliers = 300, 700
    p, n = _oriented_points(rng, inliers + outliers)
    T = make_transform(random_rotation(rng), [0.05, 0.02, 0.8])
    scene_p, scene_n = apply(T, p), rotate(T, n)
    scene_p[:inliers] += rng.normal(0, 0.001, (inliers, 3))  # 1 mm noise on the inliers
    # Outliers: scene points paired with random, wrong model points.
    wrong = rng.permutation(np.arange(inliers, inliers + outliers))
    model_p, model_n = p.copy(), n.copy()
    model_p[inliers:], model_n[inliers:] = p[wrong], n[wrong]
    scene_p[inliers:] += rng.uniform(-0.1, 0.1, (outliers, 3))
    result = vote(model_p, model_n, scene_p, scene_n, p.mean(axis=0), num_angles=60, sigma_translation=0.01, candidates=200)
    assert np.rad2deg(rotation_angle(result.T_cam_model[:3, :3], T[:3, :3])) < 2.0
    assert np.linalg.norm(result.T_cam_model[:3, 3] - T[:3, 3]) < 0.005
    assert result.num_votes == 60000 and result.density > 10


def test_voting_needs_correspondences():
    from pointvotenet.errors import InputError

    with pytest.raises(InputError):
        vote(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(3))
