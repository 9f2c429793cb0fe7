"""ICP convergence and the verification loss with occlusion removal."""
import numpy as np
from scipy.spatial import cKDTree

from pointvotenet.icp import refine_icp
from pointvotenet.mesh import sample_surface
from pointvotenet.transforms import apply, axis_angle_to_matrix, make_transform, rotation_angle
from pointvotenet.verification import DepthBuffer, verify, visible_model_points

from conftest import box_mesh

K = np.array([[572.0, 0, 320.0], [0, 572.0, 240.0], [0, 0, 1]])


def _scene(rng):
    pts, normals, _ = sample_surface(box_mesh((0.12, 0.08, 0.06)), 8000, rng)
    T = make_transform(axis_angle_to_matrix([1, 1, 0], 0.6), [0.02, -0.01, 0.8])
    visible = visible_model_points(T, pts, normals, None, 0.0)
    return pts, normals, T, apply(T, pts[visible])


def test_icp_converges_from_5_degrees_and_1_cm():
    rng = np.random.default_rng(0)
    pts, normals, T, scene = _scene(rng)
    start = make_transform(axis_angle_to_matrix([0.3, -1, 0.5], np.deg2rad(5)), [0.006, -0.006, 0.0055]) @ T
    result = refine_icp(pts[visible_model_points(start, pts, normals, None, 0.0)], scene, start)
    assert np.rad2deg(rotation_angle(result.T_cam_model[:3, :3], T[:3, :3])) < 0.5
    assert np.linalg.norm(result.T_cam_model[:3, 3] - T[:3, 3]) < 0.002
    assert result.fitness > 0.9


def test_verification_ranks_the_true_pose_first():
    rng = np.random.default_rng(1)
    pts, normals, T, scene = _scene(rng)
    scene = scene + rng.normal(0, 0.001, scene.shape)  # sensor noise
    tree = cKDTree(scene)
    buffer = DepthBuffer.from_points(scene, K, 640, 480)
    true = verify(T, pts, normals, None, tree, None, 10.0, buffer)
    for angle, shift in ((3, 0.0), (0, 0.005), (10, 0.01)):
        wrong = make_transform(axis_angle_to_matrix([0, 0, 1], np.deg2rad(angle)), [shift, 0, 0]) @ T
        assert verify(wrong, pts, normals, None, tree, None, 10.0, buffer).l_loc > true.l_loc
    # A lower KDE score (less voting support) makes the same fit worse.
    assert verify(T, pts, normals, None, tree, None, 5.0, buffer).l_loc > true.l_loc


def test_occluded_model_points_are_removed():
    rng = np.random.default_rng(2)
    pts, normals, T, scene = _scene(rng)
    # A wall 5 cm in front of the object hides its left half (x < 0.02 in the camera frame).
    g = np.linspace(-0.15, 0.15, 500)  # denser than the pixels, as a depth image is
    x, y = np.meshgrid(g, g)
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.7)], axis=1)
    wall = wall[wall[:, 0] < 0.02 * 0.7 / 0.8]
    buffer = DepthBuffer.from_points(np.concatenate([scene, wall]), K, 640, 480)
    posed = apply(T, pts)
    visible = visible_model_points(T, pts, normals, buffer, 0.01)
    facing = visible_model_points(T, pts, normals, None, 0.01)
    hidden_side = posed[:, 0] / posed[:, 2] < 0.02 / 0.8 - 0.01
    assert not visible[hidden_side].any()  # behind the wall: removed
    assert visible[facing & ~hidden_side & (posed[:, 0] / posed[:, 2] > 0.02 / 0.8 + 0.01)].all()
    assert not visible[~facing].any()  # facing away: removed
