"""Rotational subgroup voting against known poses."""
import numpy as np
import pytest

from pointvotenet.detection.voting import Correspondences, cast_votes, vote_batch
from pointvotenet.geometry.transforms import apply, make_transform, random_rotation, rotate, rotation_angle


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
    result = vote_batch([Correspondences(model_p, model_n, scene_p, scene_n)], p.mean(axis=0), num_angles=60,
                        sigma_translation=0.01, candidates=200)[0]
    assert np.rad2deg(rotation_angle(result.T_cam_model[:3, :3], T[:3, :3])) < 2.0
    assert np.linalg.norm(result.T_cam_model[:3, 3] - T[:3, 3]) < 0.005
    assert result.num_votes == 60000 and result.density > 10


def test_voting_needs_correspondences():
    from pointvotenet.errors import InputError

    with pytest.raises(InputError):
        vote_batch([Correspondences(*(np.zeros((0, 3)),) * 4)], np.zeros(3))


def test_stage_two_finds_the_densest_vote_of_a_brute_force_search():
    rng = np.random.default_rng(2)
    p, n = _oriented_points(rng, 40)
    T = make_transform(random_rotation(rng), [0.0, 0.0, 0.7])
    scene_p = apply(T, p) + rng.normal(0, 0.003, (40, 3))
    scene_n = rotate(T, n)
    c = p.mean(axis=0)
    angles, sigma_t, sigma_r = 12, 0.01, np.deg2rad(22.5)
    # No mean shift: the winner is one of the votes (a candidate: the first vote of its cell).
    result = vote_batch([Correspondences(p, n, scene_p, scene_n)], c, angles, sigma_t, 22.5, 2.0, 45.0,
                        candidates=10**6, average=False)[0]
    R, t = cast_votes(p, n, scene_p, scene_n, c, angles)
    R, t = R.reshape(-1, 3, 3), t.reshape(-1, 3)
    owner = np.repeat(np.arange(40), angles)
    d2 = ((t[:, None] - t[None]) ** 2).sum(axis=2)
    theta = np.arccos(np.clip((np.einsum("aij,bij->ab", R, R) - 1) / 2, -1, 1))
    near = (d2 <= (2 * sigma_t) ** 2) & (theta <= np.deg2rad(45.0)) & (owner[:, None] != owner[None])
    density = np.where(near, np.exp(-d2 / (2 * sigma_t**2) - theta**2 / (2 * sigma_r**2)), 0).sum(axis=1)
    winner = np.flatnonzero(np.all(np.isclose(R, result.T_cam_model[:3, :3]), axis=(1, 2)) &
                            np.all(np.isclose(t - R @ c, result.T_cam_model[:3, 3]), axis=1))
    assert len(winner) >= 1
    # Its density is the exact kernel sum over all votes (neighbour search loses none) ...
    assert result.density == pytest.approx(density[winner[0]], rel=1e-5)  # float32 distances and angles
    # ... and it is near the densest vote of all (one candidate per cell of one sigma).
    assert result.density >= 0.95 * density.max()


def test_keypoints_of_a_thin_plate_keep_both_face_normals_and_vote_the_pose():
    from pointvotenet.evaluation.metrics import pose_error
    from pointvotenet.model.keypoints import build_object_model, keypoint_normal_sets
    from pointvotenet.synth.shapes import box

    mesh = box((0.16, 0.08, 0.008), subdivisions=8)  # 8 mm thick: every 2.5 cm voxel holds both faces
    model = build_object_model(1, mesh, mesh.diagonal, np.eye(4)[None], 0.025, 20000, np.random.default_rng(0))
    assert np.allclose(np.linalg.norm(model.keypoint_normals, axis=1), 1.0)  # no zero normal where the faces cancel
    sets = keypoint_normal_sets(model, 2)
    assert sets.count.max() == 2 and keypoint_normal_sets(model, 1).count.max() == 1
    inner = np.flatnonzero((np.abs(model.keypoints[:, 0]) < 0.05) & (np.abs(model.keypoints[:, 1]) < 0.02))
    assert len(inner) > 0
    for k in inner:  # both faces, within 12 degrees of +z and -z
        z = sets.normals[sets.start[k]:sets.start[k] + sets.count[k], 2]
        assert sets.count[k] == 2 and z.max() > 0.98 and z.min() < -0.98
    rows, normals = sets.expand(np.array([inner[0], inner[0], inner[-1]]))
    assert rows.tolist() == [0, 0, 1, 1, 2, 2] and np.allclose(normals[:2], normals[2:4])
    # The camera sees one face; each labelled point votes with both of its keypoint's normals.
    rng = np.random.default_rng(3)
    facing = np.flatnonzero(model.surface_normals[:, 2] < -0.9)
    for _ in range(4):
        T = make_transform(_tilt(rng), [0.02, -0.01, 0.7])
        pick = rng.choice(facing, 300, replace=False)
        key = model.label_points(model.surface_points[pick]) - 1
        rows, normals = sets.expand(key)
        voted = vote_batch([Correspondences(model.keypoints[key[rows]], normals, apply(T, model.surface_points[pick][rows]),
                                            rotate(T, model.surface_normals[pick][rows]))], model.centroid, 30)[0]
        assert pose_error(voted.T_cam_model, T, model.surface_points[::20], False)[0] < 0.01


def _tilt(rng):
    """A rotation that keeps the plate's -z face towards a camera looking down +z."""
    from scipy.spatial.transform import Rotation
    return Rotation.from_euler("xyz", [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0, 2 * np.pi)]).as_matrix()


def test_a_second_mode_is_the_second_pose_the_votes_hold():
    rng = np.random.default_rng(5)
    p, n = _oriented_points(rng, 300)
    T_one = make_transform(random_rotation(rng), [0.05, 0.02, 0.8])
    T_two = make_transform(random_rotation(rng), [-0.2, 0.1, 0.9])  # far from the first in both
    many, few = p[:200], p[200:]  # two thirds of the correspondences see the first pose
    scene_p = np.concatenate([apply(T_one, many), apply(T_two, few)])
    scene_n = np.concatenate([rotate(T_one, n[:200]), rotate(T_two, n[200:])])
    batch = [Correspondences(p, n, scene_p, scene_n)]
    single = vote_batch(batch, p.mean(axis=0), 60, candidates=400)[0]
    assert single.alternatives == []
    result = vote_batch(batch, p.mean(axis=0), 60, candidates=400, modes=3)[0]
    assert np.allclose(result.T_cam_model, single.T_cam_model)  # the first mode is as without modes
    assert np.linalg.norm(result.T_cam_model[:3, 3] - T_one[:3, 3]) < 0.005
    assert len(result.alternatives) >= 1
    second = result.alternatives[0]
    assert np.linalg.norm(second.T_cam_model[:3, 3] - T_two[:3, 3]) < 0.005
    assert np.rad2deg(rotation_angle(second.T_cam_model[:3, :3], T_two[:3, :3])) < 2.0
    assert single.density > second.density > 10
    assert all(a.density <= second.density for a in result.alternatives[1:])
