"""Geometry kernels against naive references and properties."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pointvotenet.errors import InputError
from pointvotenet.geometry.features import estimate_normals
from pointvotenet.geometry.neighbourhoods import RadiusIndex, radius_pairs, sphere_neighbourhoods
from pointvotenet.geometry.symmetry import symmetry_transforms
from pointvotenet.geometry.transforms import (
    apply,
    axis_angle_to_matrix,
    compose,
    invert,
    kabsch,
    make_transform,
    random_rotation,
    rotation_angle,
)
from pointvotenet.geometry.voxel import voxel_downsample


def test_voxel_downsample_matches_naive_dictionary():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.3, 0.3, (3000, 3))
    colors = rng.random((3000, 3))
    grid = voxel_downsample(points, 0.05, colors)
    origin = points.min(axis=0)
    cells: dict = {}
    for p, c in zip(points, colors):
        cells.setdefault(tuple(np.floor((p - origin) / 0.05).astype(int)), []).append((p, c))
    assert len(grid.points) == len(cells)
    naive = sorted((np.mean([p for p, _ in v], axis=0).tolist(), np.mean([c for _, c in v], axis=0).tolist()) for v in cells.values())
    ours = sorted(zip(grid.points.tolist(), grid.attributes.tolist()))
    assert np.allclose([a for a, _ in ours], [a for a, _ in naive])
    assert np.allclose([b for _, b in ours], [b for _, b in naive])
    assert grid.counts.sum() == 3000
    assert np.allclose(grid.points[grid.inverse][:5], [np.mean([p for p, _ in cells[tuple(np.floor((q - origin) / 0.05).astype(int))]], axis=0) for q in points[:5]])


def test_voxel_downsample_rejects_nan_and_empty_is_empty():
    with pytest.raises(InputError, match="NaN"):
        voxel_downsample(np.array([[0.0, np.nan, 0.0]]), 0.1)
    assert len(voxel_downsample(np.zeros((0, 3)), 0.1).points) == 0


def _naive_normals(points, queries, radius, viewpoint):
    normals, curv = [], []
    for p in queries:
        nb = points[np.linalg.norm(points - p, axis=1) <= radius]
        nb = nb[np.argsort(np.linalg.norm(nb - p, axis=1))[:64]]
        w, V = np.linalg.eigh(np.cov(nb.T, bias=True))
        n = V[:, 0] * np.sign(np.dot(V[:, 0], viewpoint - p) or 1.0)
        normals.append(n)
        curv.append(w[0] / w.sum())
    return np.array(normals), np.array(curv)


@pytest.mark.parametrize("count", [20000, 3000])  # dense: Open3D's nearest 64; thinned: one flat search
def test_normals_and_curvature_match_naive_reference_on_a_sphere(count):
    rng = np.random.default_rng(2)
    d = rng.standard_normal((count, 3))
    sphere = 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0, 0, 0.5]
    feats = estimate_normals(sphere, radius=0.01, viewpoint=np.zeros(3))
    ref_n, ref_c = _naive_normals(sphere, sphere[:200], 0.01, np.zeros(3))
    assert np.allclose(feats.normals[:200], ref_n, atol=1e-6)
    assert np.allclose(feats.curvature[:200], ref_c, atol=1e-6)
    # Facing the camera at the origin: the visible cap's normals point to -z.
    to_cam = -sphere
    assert np.all(np.einsum("ij,ij->i", feats.normals, to_cam) >= 0)


def test_normals_on_a_plane_face_the_camera_with_zero_curvature():
    g = np.linspace(-0.05, 0.05, 40)
    x, y = np.meshgrid(g, g)
    plane = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.7)], axis=1)
    feats = estimate_normals(plane, radius=0.01)
    assert np.allclose(feats.normals, [0, 0, -1], atol=1e-9)
    assert np.allclose(feats.curvature, 0, atol=1e-9)


def test_isolated_point_gets_view_direction():
    pts = np.array([[0, 0, 1.0], [0.5, 0, 1.0], [0.0, 0.5, 1.0]])
    feats = estimate_normals(pts, radius=0.01)
    assert np.allclose(feats.normals[0], [0, 0, -1]) and feats.curvature[0] == 0


def test_sphere_neighbourhoods_exact_count_and_real_members():
    rng = np.random.default_rng(3)
    points = rng.uniform(0, 1, (5000, 3))
    anchors = np.array([[0.5, 0.5, 0.5], [0.02, 0.02, 0.02], [5.0, 5.0, 5.0]])
    nb = sphere_neighbourhoods(points, anchors, 0.2, 64, rng)
    brute = [np.flatnonzero(np.linalg.norm(points - a, axis=1) <= 0.2) for a in anchors]
    assert nb.indices.shape == (3, 64)
    assert nb.counts.tolist() == [min(len(b), 64) for b in brute]
    assert set(nb.indices[0]) <= set(brute[0]) and len(set(nb.indices[0])) == 64  # no repeats
    # The corner sphere holds fewer than 64: all real points appear, padded by repeats.
    assert nb.counts[1] < 64 and set(nb.indices[1]) == set(brute[1])
    assert (nb.indices[2] == -1).all() and nb.counts[2] == 0


def test_radius_pairs_match_a_kd_tree():
    rng = np.random.default_rng(6)
    points = rng.uniform(0, 1, (4000, 3))
    queries = rng.uniform(-0.2, 1.2, (300, 3))
    pairs = radius_pairs(points, queries, 0.15)
    reference = cKDTree(points).query_ball_point(queries, 0.15)
    assert pairs.counts.tolist() == [len(r) for r in reference]
    assert all(sorted(pairs.members[pairs.splits[q]:pairs.splits[q + 1]]) == sorted(reference[q]) for q in range(300))
    assert pairs.rows.tolist() == np.repeat(np.arange(300), [len(r) for r in reference]).tolist()
    empty = radius_pairs(points, np.zeros((0, 3)), 0.15)
    assert empty.splits.tolist() == [0] and len(empty.members) == 0


def test_one_radius_index_searches_exactly_at_other_radii():
    """A scene keeps one index (built for its 1 cm features) for spheres of every object's size."""
    rng = np.random.default_rng(7)
    points = rng.uniform(0, 1, (6000, 3))
    queries = rng.uniform(0, 1, (50, 3))
    index = RadiusIndex(points, 0.01)
    tree = cKDTree(points)
    for radius in (0.005, 0.03, 0.2):
        pairs = index.pairs(queries, radius)
        reference = tree.query_ball_point(queries, radius)
        assert pairs.counts.tolist() == [len(r) for r in reference]
        assert all(sorted(pairs.members[pairs.splits[q]:pairs.splits[q + 1]]) == sorted(reference[q]) for q in range(50))
    with pytest.raises(InputError, match="radius index holds"):
        sphere_neighbourhoods(points[:100], queries, 0.2, 64, rng, subset_oversample=0, index=index)


def test_anchor_pruning_drops_sparse_and_planar_spheres_judged_on_their_own_samples():
    from pointvotenet.config import ConfigError, check_ranges, preset
    from pointvotenet.detection.proposal import Proposer
    from pointvotenet.geometry.features import prepare_scene

    rng = np.random.default_rng(8)
    g = np.arange(-0.3, 0.3, 0.004)
    x, y = np.meshgrid(g, g)
    plane = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.8)], axis=1)  # a table seen from above
    d = rng.standard_normal((4000, 3))
    ball = 0.04 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.0, 0.0, 0.76]  # an object on it
    stray = np.array([[0.6, 0.6, 0.8], [0.61, 0.6, 0.8]])  # two lone points far off
    scene = prepare_scene(np.concatenate([plane, ball, stray]), None, 0.01, 64, 0.004)
    config = preset("fast")
    proposer = Proposer(config, None, 0.06)
    anchors = np.array([[0.0, 0.0, 0.76], [0.2, 0.2, 0.8], [0.6, 0.6, 0.8]])
    samples = proposer.neighbourhoods(scene, anchors, config.proposal.prescreen_points, rng)
    assert samples.counts.tolist()[::2] == [64, 2]  # the stray points' sphere holds only them
    assert proposer.worth_scoring(scene, samples).tolist() == [True, False, False]
    # What sample() passes on: the kept anchors with their samples.
    kept, indices = proposer.sample(scene, rng)
    assert len(kept) == len(indices) and indices.shape[1] == config.proposal.prescreen_points
    assert np.linalg.norm(kept - [0.0, 0.0, 0.76], axis=1).min() < 0.05  # the object's anchors stay
    assert np.all(np.abs(kept[:, :2]).max(axis=1) < 0.2)  # the table far from it does not
    config.anchors.min_points = 0
    config.anchors.min_variation = 0.0  # the paper: every anchor is scored
    assert proposer.worth_scoring(scene, samples).tolist() == [True, True, True]
    # The count is read from the first sample, so it may not ask for more points than it holds.
    config.anchors.min_points = config.proposal.prescreen_points + 1
    with pytest.raises(ConfigError, match="anchors.min_points"):
        check_ranges(config)


@pytest.mark.parametrize("oversample", [0.0, 2.0])
def test_sphere_sampling_is_uniform_and_independent_of_point_order(oversample):
    from pointvotenet.geometry.neighbourhoods import SUBSET_MIN_ANCHORS

    rng = np.random.default_rng(5)
    points = rng.uniform(0, 1, (20000, 3))
    # Four anchors checked, and enough others for the random share to be searched first.
    checked = np.array([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [0.3, 0.3, 0.3], [5.0, 5.0, 5.0]])
    anchors = np.concatenate([checked, rng.uniform(0.2, 0.8, (SUBSET_MIN_ANCHORS, 3))])
    brute = [np.flatnonzero(np.linalg.norm(points - a, axis=1) <= 0.2) for a in checked]
    hits = np.zeros(len(points))
    first_column = np.zeros(len(points))
    for _ in range(300):
        nb = sphere_neighbourhoods(points, anchors, 0.2, 64, rng, subset_oversample=oversample)
        assert nb.counts[:4].tolist() == [64, 64, 64, 0]
        for a in range(3):
            assert set(nb.indices[a]) <= set(brute[a]) and len(set(nb.indices[a])) == 64
        assert (nb.indices[3] == -1).all()
        np.add.at(hits, nb.indices[0], 1)
        np.add.at(first_column, nb.indices[0, 0], 1)
    # Every member of the centre sphere (about 670 points) is drawn with probability 64 / count,
    # whatever its place in the search's output (no spatial bias from the hash grid's order)
    # and whether or not it was searched in a random subset of the scene first.
    expected = 300 * 64 / len(brute[0])
    inside = hits[brute[0]]
    assert abs(inside.mean() - expected) < 1e-9 and inside.std() < 2.0 * np.sqrt(expected)
    assert hits[np.setdiff1d(np.arange(len(points)), np.concatenate(brute))].sum() == 0
    # The first column is as spread as the rest: its points' mean lies near the sphere's centre.
    chosen = points[np.repeat(np.arange(len(points)), first_column.astype(int))]
    assert np.linalg.norm(chosen.mean(axis=0) - checked[0]) < 0.03


@pytest.mark.parametrize("oversample", [0.0, 2.0])
def test_overlapping_spheres_draw_their_samples_independently(oversample):
    """Two anchors at one place share about N^2 / count points (independent draws), not all N:
    the top anchors are the best of many samples, and shared draws would make them fewer."""
    from pointvotenet.geometry.neighbourhoods import SUBSET_MIN_ANCHORS

    rng = np.random.default_rng(12)
    points = rng.uniform(0, 1, (20000, 3))
    anchors = np.repeat([[0.5, 0.5, 0.5]], SUBSET_MIN_ANCHORS, axis=0)
    nb = sphere_neighbourhoods(points, anchors, 0.2, 64, rng, subset_oversample=oversample)
    shared = [len(np.intersect1d(nb.indices[0], nb.indices[k])) for k in range(1, SUBSET_MIN_ANCHORS)]
    count = int(np.sum(np.linalg.norm(points - anchors[0], axis=1) <= 0.2))
    # Without the subset N^2 / count (about 6); through a share of about 2N points, a share of N
    # (about 24 here), still far from the N that one draw shared by both would give.
    assert np.mean(shared) < (64 * 64 / count + 3 if oversample == 0 else 40)


def test_transforms_compose_invert_apply():
    rng = np.random.default_rng(4)
    T_a_b = make_transform(random_rotation(rng), rng.normal(size=3))
    T_b_c = make_transform(random_rotation(rng), rng.normal(size=3))
    p = rng.normal(size=(10, 3))
    assert np.allclose(apply(compose(T_a_b, T_b_c), p), apply(T_a_b, apply(T_b_c, p)))
    assert np.allclose(compose(T_a_b, invert(T_a_b)), np.eye(4))
    assert np.allclose(invert(np.stack([T_a_b, T_b_c])), np.linalg.inv(np.stack([T_a_b, T_b_c])))


def test_kabsch_recovers_transform_and_never_reflects():
    rng = np.random.default_rng(5)
    T = make_transform(random_rotation(rng), [0.1, -0.2, 0.8])
    src = rng.normal(size=(50, 3))
    assert np.allclose(kabsch(src, apply(T, src)), T, atol=1e-10)
    mirrored = src * [1, 1, -1]
    R = kabsch(src, mirrored)[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_rotation_angle_and_axis_angle():
    R = axis_angle_to_matrix([0, 0, 1], np.deg2rad(30))
    assert np.rad2deg(rotation_angle(np.eye(3), R)) == pytest.approx(30)
    assert np.allclose(R @ [1, 0, 0], [np.cos(np.pi / 6), np.sin(np.pi / 6), 0])


def test_symmetry_transforms_map_the_object_onto_itself():
    rng = np.random.default_rng(6)
    # A cylinder of radius 3 cm about z, offset 1 cm along z.
    theta = rng.uniform(0, 2 * np.pi, 2000)
    cyl = np.stack([0.03 * np.cos(theta), 0.03 * np.sin(theta), rng.uniform(-0.04, 0.06, 2000)], axis=1)
    S = symmetry_transforms([], [(np.array([0, 0, 1.0]), np.array([0, 0, 0.01]))], continuous_step_deg=10)
    assert S.shape == (36, 4, 4) and np.allclose(S[0], np.eye(4))
    for T in S:  # every transform keeps the points on the same cylinder and z-range
        moved = apply(T, cyl)
        assert np.allclose(np.linalg.norm(moved[:, :2], axis=1), 0.03)
        assert np.allclose(moved[:, 2], cyl[:, 2])
    assert np.rad2deg(rotation_angle(S[1, :3, :3], np.eye(3))) == pytest.approx(10)
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    both = symmetry_transforms([flip], [(np.array([0, 0, 1.0]), np.zeros(3))], continuous_step_deg=90)
    assert both.shape == (8, 4, 4)


def test_radius_covariances_match_a_brute_force_sum():
    from pointvotenet.geometry.features import radius_covariances

    rng = np.random.default_rng(7)
    points = rng.uniform(0, 0.1, (2000, 3)) + [0.0, 0.0, 0.8]
    cov, count = radius_covariances(points, 0.01)
    for i in rng.choice(2000, 50, replace=False):
        nb = points[np.linalg.norm(points - points[i], axis=1) < 0.01]
        assert count[i] == len(nb)
        assert np.allclose(cov[i], np.cov(nb.T, bias=True), atol=1e-12)


def test_smallest_eigenvector_matches_eigh_with_degenerate_matrices():
    from pointvotenet.geometry.features import smallest_eigenvector

    rng = np.random.default_rng(8)
    X = rng.standard_normal((2000, 3, 3)) * [1.0, 1.0, 0.01]  # flat neighbourhoods, as on surfaces
    special = np.stack([np.zeros((3, 3)), np.eye(3), np.diag([1.0, 1.0, 0.0]), np.diag([2.0, 0.0, 0.0])])
    cov = np.concatenate([X @ X.transpose(0, 2, 1), special])
    vec, curvature = smallest_eigenvector(cov)
    w, V = np.linalg.eigh(cov[:2000])
    assert np.allclose(curvature[:2000], w[:, 0] / w.sum(axis=1), atol=1e-10)
    assert np.allclose(np.abs(np.einsum("nd,nd->n", vec[:2000], V[:, :, 0])), 1.0, atol=1e-9)
    assert np.allclose(np.linalg.norm(vec, axis=1), 1.0)
    assert np.allclose(curvature[2000:], [0.0, 1 / 3, 0.0, 0.0])
    # A repeated smallest eigenvalue: any unit vector of its eigenspace.
    eigenvalues = np.array([0.0, 1.0, 0.0, 0.0])
    assert np.allclose(np.einsum("nij,nj->ni", cov[2000:], vec[2000:]), eigenvalues[:, None] * vec[2000:])


def test_typical_neighbours_with_and_without_an_index():
    from pointvotenet.geometry.features import typical_neighbours

    g = np.arange(0, 0.2, 0.002)
    x, y = np.meshgrid(g, g)
    plane = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.6)], axis=1)  # 2 mm grid: ~78 in 1 cm
    exact = np.mean([np.sum(np.linalg.norm(plane - p, axis=1) < 0.01) for p in plane[::10]])  # its probes
    assert typical_neighbours(plane, 0.01, RadiusIndex(plane)) == pytest.approx(exact, rel=0.05)
    assert typical_neighbours(plane, 0.01, indexed=2000) == pytest.approx(exact, rel=0.15)


@pytest.mark.parametrize("scale", [1, 2**40])  # packed keys; members too large to pack: argsort
def test_shuffle_within_rows_permutes_each_row_in_place(scale):
    from pointvotenet.geometry.neighbourhoods import RadiusPairs, _shuffled_within_rows

    rng = np.random.default_rng(9)
    splits = np.array([0, 5, 5, 12, 40])
    members = rng.permutation(40).astype(np.int64) * scale
    pairs = RadiusPairs(members, splits)
    shuffled = _shuffled_within_rows(members, pairs, rng)
    for lo, hi in zip(splits[:-1], splits[1:]):
        assert sorted(shuffled[lo:hi]) == sorted(members[lo:hi])
    assert not np.array_equal(shuffled, members)


def test_prescreen_scores_the_best_share_again_and_ranks_it_first():
    from pointvotenet.config import preset
    from pointvotenet.detection.proposal import Proposer
    from pointvotenet.geometry.features import prepare_scene

    class Nearness:
        """A stand-in classifier: the logit is how near the sample's mean lies to a target,
        in cm, and a sample of fewer points is noisier."""

        def classify(self, features, indices, batch=None):
            means = features[indices][:, :, :3].mean(axis=1)
            noise = np.random.default_rng(len(indices)).normal(0.0, 0.3 if indices.shape[1] < 128 else 0.0, len(means))
            return (-100 * np.linalg.norm(means - [0.1, 0.0, 0.8], axis=1) + noise).astype(np.float32)

    rng = np.random.default_rng(3)
    g = np.arange(-0.3, 0.3, 0.004)
    x, y = np.meshgrid(g, g)
    plane = np.stack([x.ravel(), y.ravel(), 0.8 + 0.05 * np.sin(20 * x.ravel())], axis=1)
    scene = prepare_scene(plane, None, 0.01, 64, 0.004)
    config = preset("fast")
    config.proposal.prescreen_points, config.proposal.prescreen_keep, config.proposal.prescreen_min = 32, 0.1, 20
    config.anchors.min_points = 32  # the pruning reads the 32-point samples
    proposer = Proposer(config, Nearness(), 0.05)
    features = scene.point_features(False)
    anchors, indices = proposer.sample(scene, rng)
    assert indices.shape == (len(anchors), 32) and len(anchors) > 100
    first = proposer.score(features, indices)
    passed = proposer.rescored(first)
    assert len(passed) == max(20, int(np.ceil(0.1 * len(anchors))))
    final = proposer.rescore(scene, features, anchors, first, rng)
    rest = np.setdiff1d(np.arange(len(anchors)), passed)
    assert final[passed].min() >= final[rest].max()  # every anchor scored twice ranks first
    assert np.all(final[rest] <= first[rest])  # the others are never raised
    assert not np.array_equal(final[passed], first[passed])  # the best share was scored again
    # The best anchor after the second scoring is one of those nearest the target.
    near = np.linalg.norm(anchors - [0.1, 0.0, 0.8], axis=1)
    assert near[int(np.argmax(final))] <= near.min() + 0.01
    config.proposal.prescreen_min = len(anchors) + 5
    assert len(proposer.rescored(first)) == len(anchors)
