"""The depth score: a posed model rendered and read against the observed depth image."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import box_mesh

from pointvotenet.config import preset
from pointvotenet.detection.depth_check import DepthChecker, ObservedImage, claims_overlap, depth_normals
from pointvotenet.geometry.plane import Plane
from pointvotenet.geometry.transforms import make_transform
from pointvotenet.io.mesh import sample_surface
from pointvotenet.synth.render import MeshDepth

K = np.array([[286.0, 0.0, 160.0], [0.0, 286.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240
# A box turned so that three faces show, 0.6 m in front of the camera.
ANGLE = np.radians(35.0)
R = np.array([[np.cos(ANGLE), 0, np.sin(ANGLE)], [0, 1, 0], [-np.sin(ANGLE), 0, np.cos(ANGLE)]]) @ \
    np.array([[1, 0, 0], [0, np.cos(0.5), -np.sin(0.5)], [0, np.sin(0.5), np.cos(0.5)]])
T_TRUE = make_transform(R, [0.0, 0.0, 0.6])
RED, BLUE = (0.8, 0.2, 0.1), (0.1, 0.2, 0.8)


def _scene(color=RED, wall_m=1.0, gain=(1.0, 1.0, 1.0)):
    """A wall at ``wall_m`` with the box in front of it: depth (m) and colours per pixel."""
    mesh = box_mesh(color=color)
    depth = MeshDepth(mesh).render(T_TRUE, K, W, H)
    on_box = depth > 0
    depth = np.where(on_box, depth, wall_m)
    rgb = np.where(on_box[..., None], np.array(color), np.array([0.5, 0.5, 0.5])) * np.array(gain)
    return depth, np.clip(rgb, 0, 1)


def _observed(depth, rgb):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    points = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return ObservedImage.build(K, depth, points, rgb[v, u], np.stack([v, u], axis=1), W, H)


@pytest.fixture(scope="module")
def checker():
    points, normals, colors = sample_surface(box_mesh(color=RED), 8000, np.random.default_rng(0))
    return DepthChecker(preset("fast").verification, points, normals, colors)


def test_the_true_pose_is_explained_and_poses_off_the_surface_are_not(checker):
    observed = _observed(*_scene())
    right = checker(T_TRUE, observed)
    assert right.explained > 0.85 and right.violations + right.occluded < 0.1 * right.cells
    behind = checker(make_transform(R, [0.0, 0.0, 0.65]), observed)  # the observed surface in front: occluded
    assert behind.occluded > 0.8 * behind.cells and behind.explained < 0.15
    ahead = checker(make_transform(R, [0.0, 0.0, 0.55]), observed)  # the camera sees through it: free space
    assert ahead.violations > 0.8 * ahead.cells and ahead.explained < 0.15
    aside = checker(make_transform(R, [0.08, 0.0, 0.6]), observed)  # beside the box, in front of the wall
    assert aside.explained < 0.4 < right.explained


def test_poses_checked_together_are_checked_as_one_at_a_time(checker):
    observed = _observed(*_scene())
    support = Plane(np.array([0.0, 0.0, -1.0]), 1.0, np.zeros(0, np.int64))  # the wall
    poses = [T_TRUE, make_transform(R, [0.0, 0.0, 0.65]), make_transform(R, [0.08, 0.0, 0.6]),
             make_transform(R, [0.0, 0.0, -0.6]), make_transform(R, [5.0, 0.0, 0.6]), T_TRUE]
    together = checker.check_each(np.array(poses), observed, support)
    assert len(together) == len(poses) and together[0].explained > 0.85 and together[3].cells == 0
    for pose, check in zip(poses, together):
        alone = checker(pose, observed, support)
        assert (check.cells, check.inliers, check.violations, check.occluded, check.missing, check.stride,
                check.probes, check.continued) == (alone.cells, alone.inliers, alone.violations, alone.occluded,
                                                  alone.missing, alone.stride, alone.probes, alone.continued)
        assert check.explained == pytest.approx(alone.explained, rel=1e-12, abs=1e-15)
        assert np.array_equal(check.claimed, alone.claimed)


def test_counts_sum_to_the_silhouette_and_missing_depth_is_counted(checker):
    depth, rgb = _scene()
    depth[:, :160] = 0.0  # the left half without depth
    check = checker(T_TRUE, _observed(depth, rgb))
    assert check.inliers + check.violations + check.occluded + check.missing == check.cells
    assert check.missing > 0.2 * check.cells
    full = checker(T_TRUE, _observed(*_scene()))
    assert check.cells == full.cells and check.inliers < full.inliers


def test_white_balance_and_exposure_do_not_change_the_score_but_another_colour_does(checker):
    right = checker(T_TRUE, _observed(*_scene()))
    balanced = checker(T_TRUE, _observed(*_scene(gain=(1.2, 1.0, 0.7))))  # a warmer, darker camera
    assert abs(balanced.explained - right.explained) < 0.03
    blue = checker(T_TRUE, _observed(*_scene(color=BLUE)))
    assert blue.explained < 0.5 * right.explained


def test_observed_normals_face_the_camera():
    depth, _ = _scene()
    v, u = np.mgrid[0:H, 0:W].reshape(2, -1)
    normals = depth_normals(depth, K, v, u)
    known = np.any(normals != 0, axis=1)
    assert 0.8 < known.mean() < 1.0  # not at the image's border nor across the box's outline
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], axis=1)
    assert np.all(np.einsum("ij,ij->i", normals[known], rays[known]) < 0)
    assert np.allclose(normals[10 * W + 10], [0, 0, -1], atol=1e-3)  # the wall


def test_two_poses_on_the_same_pixels_overlap_and_poses_apart_do_not(checker):
    observed = _observed(*_scene())
    a = checker(T_TRUE, observed)
    b = checker(make_transform(R, [0.003, 0.0, 0.6]), observed)
    far = checker(make_transform(np.eye(3), [0.0, 0.0, 1.0 - 0.02]), observed)  # a pose on the wall, left of nothing
    assert claims_overlap(a, b) > 0.7
    assert claims_overlap(a, far) < 0.2


def test_a_pose_outside_the_image_or_behind_the_camera_explains_nothing(checker):
    observed = _observed(*_scene())
    assert checker(make_transform(R, [5.0, 0.0, 0.6]), observed).explained == 0.0
    assert checker(make_transform(R, [0.0, 0.0, -0.6]), observed).explained == 0.0


def test_a_pose_inside_a_larger_surface_ends_where_the_image_does_not_and_explains_less():
    points, normals, colors = sample_surface(box_mesh(color=RED), 8000, np.random.default_rng(0))
    config = preset("fast").verification
    config.boundary_exponent = 2.0
    checker = DepthChecker(config, points, normals, colors)
    T_face_on = make_transform(np.eye(3), [0.0, 0.0, 0.6])  # only the face at 0.58 m shows
    depth, rgb = _scene(wall_m=1.0)
    depth[:] = 1.0
    rows, cols = np.nonzero(MeshDepth(box_mesh()).render(T_face_on, K, W, H) > 0)
    depth[rows, cols] = 0.58
    alone = checker(T_face_on, _observed(depth, rgb))  # the box's face in front of a far wall
    assert alone.probes > 50 and alone.continued < 0.05 * alone.probes
    inside = checker(T_face_on, _observed(np.full((H, W), 0.58), rgb))  # a wall at the face's depth
    assert inside.continued > 0.95 * inside.probes and inside.inliers > 0.9 * inside.cells
    assert inside.explained < 0.1 < 0.8 < alone.explained
    wall = Plane(np.array([0.0, 0.0, -1.0]), 0.58, np.zeros(0, np.int64))  # the wall taken for the support
    assert checker(T_face_on, _observed(np.full((H, W), 0.58), rgb), wall).probes == 0
