"""ICP convergence and the verification loss with occlusion removal."""
import numpy as np
import pytest
from conftest import box_mesh
from scipy.spatial import cKDTree

from pointvotenet.detection.icp import SceneIcp, refine_icp
from pointvotenet.detection.verification import color_loss, explained_fraction, verify_each
from pointvotenet.geometry.plane import dominant_plane
from pointvotenet.geometry.transforms import apply, axis_angle_to_matrix, make_transform, rotation_angle
from pointvotenet.geometry.visibility import DepthBuffer, visible_model_points
from pointvotenet.io.mesh import sample_surface

K = np.array([[572.0, 0, 320.0], [0, 572.0, 240.0], [0, 0, 1]])


def verify(T, points, normals, colors, tree, scene_colors, s_kde, buffer, explained=1.0, probability=1.0, **options):
    """One pose's loss through verify_each."""
    return verify_each(np.asarray(T)[None], points, normals, colors, tree, scene_colors, [s_kde], buffer,
                       explained=[explained], probability=[probability], **options)[0]


def _scene(rng):
    pts, normals, _ = sample_surface(box_mesh((0.12, 0.08, 0.06)), 8000, rng)
    T = make_transform(axis_angle_to_matrix([1, 1, 0], 0.6), [0.02, -0.01, 0.8])
    visible = visible_model_points(T, pts, normals, None, 0.0)
    return pts, normals, T, apply(T, pts[visible])


def test_icp_converges_from_5_degrees_and_1_cm():
    rng = np.random.default_rng(0)
    pts, normals, T, scene_points = _scene(rng)
    scene = SceneIcp(scene_points)
    start = make_transform(axis_angle_to_matrix([0.3, -1, 0.5], np.deg2rad(5)), [0.006, -0.006, 0.0055]) @ T
    fixed = refine_icp(pts[visible_model_points(start, pts, normals, None, 0.0)], scene, start)
    # The side facing the camera chosen again at each distance, as the detector does.
    following = refine_icp(pts, scene, start, model_normals=normals, facing_only=True)
    for result in (fixed, following):
        assert np.rad2deg(rotation_angle(result.T_cam_model[:3, :3], T[:3, :3])) < 0.5
        assert np.linalg.norm(result.T_cam_model[:3, 3] - T[:3, 3]) < 0.002
        assert result.fitness > 0.9
    with pytest.raises(ValueError, match="normals"):
        refine_icp(pts, scene, start, facing_only=True)


def test_icp_on_several_threads_reaches_the_pose_of_one_thread():
    rng = np.random.default_rng(2)
    pts, normals, T, scene_points = _scene(rng)
    start = make_transform(axis_angle_to_matrix([1, 0.2, -0.4], np.deg2rad(4)), [0.005, 0.004, -0.003]) @ T
    one, two = (refine_icp(pts, SceneIcp(scene_points, threads), start, model_normals=normals, facing_only=True)
                for threads in (1, 2))
    assert SceneIcp(scene_points, 1).threads == 1 and SceneIcp(scene_points).threads >= 1
    assert np.allclose(one.T_cam_model, two.T_cam_model, rtol=0, atol=1e-9)
    assert one.fitness == pytest.approx(two.fitness, abs=1e-9) and one.fitness > 0.9
    again = refine_icp(pts, SceneIcp(scene_points, 1), start, model_normals=normals, facing_only=True)
    assert np.array_equal(again.T_cam_model, one.T_cam_model)  # one thread: the same to the bit


def test_the_scene_icp_tree_finds_the_nearest_points_scipy_finds():
    rng = np.random.default_rng(3)
    _, _, _, scene = _scene(rng)
    queries = scene[rng.choice(len(scene), 500)] + rng.normal(0, 0.01, (500, 3))
    distances, indices = SceneIcp(scene).query(queries)
    expected_distances, expected_indices = cKDTree(scene).query(queries)
    assert np.array_equal(indices, expected_indices)
    assert np.allclose(distances, expected_distances, rtol=0, atol=1e-12)


def test_verification_ranks_the_true_pose_first():
    rng = np.random.default_rng(1)
    pts, normals, T, scene = _scene(rng)
    scene = scene + rng.normal(0, 0.001, scene.shape)  # sensor noise
    tree = cKDTree(scene)
    buffer = DepthBuffer.from_points(scene, K, 640, 480)
    wrong = [make_transform(axis_angle_to_matrix([0, 0, 1], np.deg2rad(angle)), [shift, 0, 0]) @ T
             for angle, shift in ((3, 0.0), (0, 0.005), (10, 0.01))]
    # The last: the true pose with a lower KDE score (less voting support), the same fit worse.
    true, *others, weaker = verify_each(np.array([T, *wrong, T]), pts, normals, None, tree, None, [10.0] * 4 + [5.0],
                                        buffer)
    assert all(other.l_loc > true.l_loc for other in others) and weaker.l_loc > true.l_loc


def test_poses_verified_together_are_verified_as_one_at_a_time():
    rng = np.random.default_rng(1)
    pts, normals, T, scene = _scene(rng)
    colors = rng.uniform(0, 1, pts.shape)
    scene_colors = rng.uniform(0, 1, scene.shape)
    tree, buffer = cKDTree(scene), DepthBuffer.from_points(scene, K, 640, 480)
    support = dominant_plane(scene, 0.005)
    poses = [T, make_transform(axis_angle_to_matrix([0, 0, 1], 0.2), [0.01, 0, 0]) @ T,
             make_transform(np.eye(3), [0.05, 0, 0]) @ T, T]
    s_kde, explained, probability = [10.0, 5.0, 10.0, 0.0], [1.0, 0.5, 0.7, 1.0], [0.9, 0.6, 0.8, 0.9]
    together = verify_each(np.array(poses), pts, normals, colors, tree, scene_colors, s_kde, buffer, explained=explained,
                           explained_exponent=2.0, support=support, color_gain=(0.5, 2.0), max_view_angle_deg=75.0,
                           probability=probability, probability_exponent=2.0)
    assert np.isfinite(together[0].l_loc) and together[0].l_loc < together[1].l_loc
    assert together[0].l_loc < together[2].l_loc < np.inf and together[3].l_loc == np.inf  # s_kde 0
    for c, check in enumerate(together):
        alone, = verify_each(poses[c][None], pts, normals, colors, tree, scene_colors, [s_kde[c]], buffer,
                             explained=[explained[c]], explained_exponent=2.0, support=support, color_gain=(0.5, 2.0),
                             max_view_angle_deg=75.0, probability=[probability[c]], probability_exponent=2.0)
        assert check.visible == alone.visible
        for name in ("l_geometric", "l_color", "l_loc"):
            assert getattr(check, name) == pytest.approx(getattr(alone, name), rel=1e-12)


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


def test_missing_depth_hides_model_points_only_when_asked():
    rng = np.random.default_rng(3)
    pts, normals, T, _ = _scene(rng)
    depth = np.full((480, 640), 2.0)  # a wall behind the object...
    depth[:, :320] = 0.0  # ...with no depth on the left half of the image
    posed = apply(T, pts)
    left = posed[:, 0] / posed[:, 2] < -0.01
    right = posed[:, 0] / posed[:, 2] > 0.01
    facing = visible_model_points(T, pts, normals, None, 0.0)
    blocks_nothing = visible_model_points(T, pts, normals, DepthBuffer.from_depth(K, depth), 0.01)
    hides = visible_model_points(T, pts, normals, DepthBuffer.from_depth(K, depth, missing_hides=True), 0.01)
    assert (facing & left).any() and (facing & right).any()
    assert np.array_equal(blocks_nothing, facing)
    assert not hides[left].any() and np.array_equal(hides[right], facing[right])


def test_points_outside_the_image_hide_only_when_asked():
    rng = np.random.default_rng(3)
    pts, normals, T, _ = _scene(rng)
    T = T.copy()
    T[0, 3] = 0.8 * 320 / 572.0  # the object's centre on the image's right edge
    depth = np.full((480, 640), 2.0)
    posed = apply(T, pts)
    outside = np.round(572.0 * posed[:, 0] / posed[:, 2] + 320) >= 640  # the pixel it falls on
    facing = visible_model_points(T, pts, normals, None, 0.0)
    assert (facing & outside).any() and (facing & ~outside).any()
    in_view = visible_model_points(T, pts, normals, DepthBuffer.from_depth(K, depth), 0.01)
    cut = visible_model_points(T, pts, normals, DepthBuffer.from_depth(K, depth, outside_hides=True), 0.01)
    assert np.array_equal(in_view, facing)
    assert not cut[outside].any() and np.array_equal(cut[~outside], facing[~outside])


def test_nearly_edge_on_model_points_hide_only_when_asked():
    # Three points 1 m in front of the camera whose normals are 30, 80 and 100 degrees from the
    # ray back to the camera: the paper keeps the first two, a 75 degree limit only the first.
    angles = np.deg2rad([30.0, 80.0, 100.0])
    pts = np.zeros((3, 3))
    normals = np.stack([np.sin(angles), np.zeros(3), -np.cos(angles)], axis=1)
    T = make_transform(np.eye(3), [0.0, 0.0, 1.0])
    assert visible_model_points(T, pts, normals, None, 0.0).tolist() == [True, True, False]
    assert visible_model_points(T, pts, normals, None, 0.0, max_view_angle_deg=75.0).tolist() == [True, False, False]
    # Posed off the optical axis the angle is to the ray, not to the axis.
    turn = axis_angle_to_matrix([0, 1, 0], np.deg2rad(20))
    shifted = make_transform(turn, turn @ np.array([0.0, 0.0, 1.0]))
    assert visible_model_points(shifted, pts, normals, None, 0.0, max_view_angle_deg=75.0).tolist() == [True, False, False]


def test_the_anchor_probability_divides_the_loss_only_when_asked():
    rng = np.random.default_rng(4)
    pts, normals, T, scene = _scene(rng)
    buffer, tree = DepthBuffer.from_points(scene, K, 640, 480), cKDTree(scene)
    sure = verify(T, pts, normals, None, tree, None, 10.0, buffer, probability=1.0, probability_exponent=2.0)
    unsure = verify(T, pts, normals, None, tree, None, 10.0, buffer, probability=0.5, probability_exponent=2.0)
    paper = verify(T, pts, normals, None, tree, None, 10.0, buffer, probability=0.5)
    assert np.isclose(unsure.l_loc, 4 * sure.l_loc) and np.isclose(paper.l_loc, sure.l_loc)

def test_explained_fraction_counts_scene_points_near_the_posed_model():
    rng = np.random.default_rng(4)
    pts, normals, T, scene = _scene(rng)
    tree = cKDTree(pts)
    assert explained_fraction(T, tree, scene, 0.005) == 1.0
    # A quarter of the points belong to something 20 cm away.
    off = apply(T, pts[:len(scene) // 3]) + T[:3, :3] @ np.array([0.0, 0.0, 0.2])
    fraction = explained_fraction(T, tree, np.concatenate([scene, off]), 0.005)
    assert abs(fraction - len(scene) / (len(scene) + len(off))) < 0.01
    turned = make_transform(axis_angle_to_matrix([0, 0, 1], np.deg2rad(90)), [0, 0, 0]) @ T
    assert explained_fraction(turned, tree, scene, 0.005) < 0.9
    assert explained_fraction(T, tree, scene[:0], 0.005) == 0.0
    # In the loss: a pose explaining half its foreground, with exponent 2, loses 4x.
    buffer = DepthBuffer.from_points(scene, K, 640, 480)
    scene_tree = cKDTree(scene)
    full = verify(T, pts, normals, None, scene_tree, None, 10.0, buffer, explained=1.0, explained_exponent=2.0)
    half = verify(T, pts, normals, None, scene_tree, None, 10.0, buffer, explained=0.5, explained_exponent=2.0)
    paper = verify(T, pts, normals, None, scene_tree, None, 10.0, buffer, explained=0.5)
    assert np.isclose(half.l_loc, 4 * full.l_loc) and np.isclose(paper.l_loc, full.l_loc)


def _table(R, centre, half=0.2, step=0.001):
    """A square table of points, ``R``'s third column along its normal, away from the camera."""
    g = np.arange(-half, half, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1) @ R.T + centre


TILT = axis_angle_to_matrix([1, 0, 0], np.deg2rad(40))  # a camera looking down at a table
UP = -TILT[:, 2]  # the table's normal, towards the camera


def test_the_dominant_plane_is_found_facing_the_camera():
    rng = np.random.default_rng(5)
    table = _table(TILT, [0, 0, 0.9])
    above = rng.uniform([-0.1, -0.1, 0.02], [0.1, 0.1, 0.15], (3000, 3))  # clutter on the table
    clutter = above[:, :2] @ TILT[:, :2].T + np.outer(above[:, 2], UP) + [0, 0, 0.9]
    points = np.concatenate([table + rng.normal(0, 0.001, table.shape), clutter])
    plane = dominant_plane(points, 0.005)
    assert np.dot(plane.normal, UP) > 0.999 and abs(plane.offset - np.dot(UP, [0, 0, -0.9])) < 0.002
    assert set(range(len(table))) >= set(plane.inliers.tolist()) and len(plane.inliers) > 0.95 * len(table)
    assert np.allclose(plane.signed_distance(clutter), above[:, 2], atol=0.003)
    assert dominant_plane(points, 0.005, min_fraction=0.99) is None and dominant_plane(points[:2], 0.005) is None
    # Fitted to a subset: about the same plane, its inliers counted among all the points.
    quick = dominant_plane(points, 0.005, max_points=2000)
    assert np.dot(quick.normal, UP) > 0.999 and abs(quick.offset - plane.offset) < 0.002
    assert abs(len(quick.inliers) - len(plane.inliers)) < 0.02 * len(table)


def test_model_points_inside_the_support_plane_count_against_the_pose():
    rng = np.random.default_rng(6)
    pts, normals, _ = sample_surface(box_mesh((0.12, 0.08, 0.06)), 8000, rng)
    # The box stands on a table 0.9 m from the camera, its bottom on the table.
    T = make_transform(TILT @ axis_angle_to_matrix([0, 0, 1], 0.4), np.array([0, 0, 0.9]) + 0.03 * UP)
    table = _table(TILT, [0, 0, 0.9])
    front = visible_model_points(T, pts, normals, None, 0.0)
    scene = np.concatenate([table, apply(T, pts[front])])
    buffer, tree = DepthBuffer.from_points(scene, K, 640, 480), cKDTree(scene)
    plane = dominant_plane(scene, 0.005)
    assert plane is not None and np.dot(plane.normal, UP) > 0.999
    # Sunk 4 cm into the table: behind the table, the lower part looks hidden.
    sunk = make_transform(np.eye(3), -0.04 * UP) @ T
    inside = plane.signed_distance(apply(sunk, pts)) < -0.01
    hidden = visible_model_points(sunk, pts, normals, buffer, 0.01)
    counted = visible_model_points(sunk, pts, normals, buffer, 0.01, plane)
    facing = visible_model_points(sunk, pts, normals, None, 0.0)
    assert (facing & inside).sum() > 300
    assert not hidden[inside].any() and counted[facing & inside].all()
    plain = verify(sunk, pts, normals, None, tree, None, 10.0, buffer)
    supported = verify(sunk, pts, normals, None, tree, None, 10.0, buffer, support=plane)
    assert supported.visible > plain.visible and supported.l_geometric > 1.3 * plain.l_geometric
    # The right pose has nothing inside the table: the same loss either way.
    right = verify(T, pts, normals, None, tree, None, 10.0, buffer, support=plane)
    assert np.isclose(right.l_loc, verify(T, pts, normals, None, tree, None, 10.0, buffer).l_loc)
    # An object wholly behind a plane (a wall in front of it) is hidden by it as before.
    behind = make_transform(np.eye(3), -0.1 * UP) @ T
    assert np.array_equal(visible_model_points(behind, pts, normals, buffer, 0.01, plane),
                          visible_model_points(behind, pts, normals, buffer, 0.01))


def test_color_gain_forgives_exposure_not_a_plain_colour():
    rng = np.random.default_rng(3)
    stripes = np.where(rng.random((500, 1)) < 0.5, [0.8, 0.1, 0.1], [0.95, 0.95, 0.95])
    darker = 0.6 * stripes + 0.01 * rng.standard_normal(stripes.shape)
    plain = np.full_like(stripes, 0.6 * stripes.mean(axis=0))  # a one-colour object as bright on average
    assert color_loss(stripes, darker, 0.5, 2.0) < 0.02 < 0.2 < color_loss(stripes, darker)  # paper: exposure is an error
    assert color_loss(stripes, plain, 0.5, 2.0) > 10 * color_loss(stripes, darker, 0.5, 2.0)
    # The gain is bounded: a scene ten times darker keeps the error left at the bound, 0.5.
    assert np.isclose(color_loss(stripes, 0.1 * stripes, 0.5, 2.0), color_loss(0.4 * stripes, np.zeros_like(stripes)))
    assert color_loss(stripes, stripes) == color_loss(stripes, stripes, 0.5, 2.0) == 1e-3  # a perfect match does not zero l_loc
