import warnings

import numpy as np
import pytest

from pointvotenet.cloud import PointCloud, depth_to_cloud, read_cloud, write_cloud
from pointvotenet.config import Config, load_config, preset, save_config
from pointvotenet.errors import ConfigError, InputError, MeshError, UnitsError
from pointvotenet.mesh import read_mesh, sample_surface, write_mesh
from pointvotenet.units import UnitsWarning

from conftest import box_mesh


def test_paper_preset_holds_the_paper_values():
    c = preset("paper")
    assert c.anchors.voxel_m == 0.025 and c.object.keypoint_voxel_m == 0.025
    assert c.sampling.num_points == 2048 and c.sampling.radius_diagonal_factor == 0.6
    assert c.proposal.top_k == 16 and c.network.encoder_widths[-1] == 1024
    assert (c.training.classification_weight, c.training.segmentation_weight) == (0.15, 0.85)
    assert (c.training.learning_rate, c.training.batch_size, c.training.epochs) == (0.001, 16, 80)
    assert (c.training.foreground_threshold_m, c.training.background_threshold_m) == (0.01, 0.02)
    assert c.features.normal_radius_m == 0.01


def test_config_yaml_round_trip(tmp_path):
    c = Config()
    c.sampling.num_points = 512
    c.network.encoder_widths = (32, 64)
    save_config(c, tmp_path / "c.yaml")
    back = load_config(tmp_path / "c.yaml")
    assert back == c and isinstance(back.network.encoder_widths, tuple)


def test_config_rejects_unknown_keys_and_bad_types(tmp_path):
    (tmp_path / "bad.yaml").write_text("sampling:\n  num_pointz: 5\n")
    with pytest.raises(ConfigError, match="unknown config key 'sampling.num_pointz'"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "bad2.yaml").write_text("sampling:\n  num_points: many\n")
    with pytest.raises(ConfigError, match="'sampling.num_points' must be int"):
        load_config(tmp_path / "bad2.yaml")
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("fastest")


def test_back_projection_of_a_hand_computed_pixel():
    K = np.array([[500.0, 0, 320.0], [0, 400.0, 240.0], [0, 0, 1]])
    depth = np.zeros((480, 640))
    depth[100, 420] = 2.0  # row 100, column 420
    depth[0, 0] = np.nan
    depth[1, 1] = np.inf
    cloud = depth_to_cloud(depth, K)
    # x = (420 - 320) * 2 / 500 = 0.4, y = (100 - 240) * 2 / 400 = -0.7
    assert cloud.points.tolist() == [[0.4, -0.7, 2.0]]
    assert cloud.pixels.tolist() == [[100, 420]]


def test_back_projection_rejects_bad_input():
    K = np.eye(3)
    with pytest.raises(InputError, match="no valid pixel"):
        depth_to_cloud(np.full((4, 4), np.nan), K)
    with pytest.raises(InputError, match="does not match depth"):
        depth_to_cloud(np.ones((4, 4)), K, rgb=np.zeros((5, 4, 3), np.uint8))


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_cloud_round_trip_and_units(tmp_path, suffix):
    rng = np.random.default_rng(0)
    cloud = PointCloud(rng.uniform(-0.5, 0.5, (100, 3)) + [0, 0, 1], rng.random((100, 3)))
    write_cloud(cloud, tmp_path / f"m{suffix}")
    back = read_cloud(tmp_path / f"m{suffix}", units="m")
    assert np.allclose(back.points, cloud.points, atol=1e-6) and np.allclose(back.colors, cloud.colors, atol=1e-2)
    write_cloud(cloud, tmp_path / f"mm{suffix}", units="mm")
    with pytest.warns(UnitsWarning, match="looks like millimetres"):
        guessed = read_cloud(tmp_path / f"mm{suffix}")
    assert np.allclose(guessed.points, cloud.points, atol=1e-5)
    with pytest.raises(UnitsError, match="declared metres.*looks like millimetres"):
        read_cloud(tmp_path / f"mm{suffix}", units="m")


def test_mesh_round_trip_in_millimetres(tmp_path):
    mesh = box_mesh()
    write_mesh(mesh, tmp_path / "box.ply", units="mm")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = read_mesh(tmp_path / "box.ply", units="mm")
    assert np.allclose(np.sort(back.vertices, axis=0), np.sort(mesh.vertices, axis=0), atol=1e-6)
    assert len(back.faces) == 12 and back.vertex_colors is not None
    with pytest.raises(UnitsError, match="declared millimetres.*looks like metres"):
        write_mesh(mesh, tmp_path / "box_m.ply", units="m")
        read_mesh(tmp_path / "box_m.ply", units="mm")


def test_mesh_without_faces_and_missing_file(tmp_path):
    write_cloud(PointCloud(np.random.default_rng(0).random((30, 3)) * 0.1), tmp_path / "points.ply")
    with pytest.raises(MeshError, match="points.ply: the mesh has no faces"):
        read_mesh(tmp_path / "points.ply", units="m")
    with pytest.raises(MeshError, match="mesh file not found"):
        read_mesh(tmp_path / "nothing.ply")
    (tmp_path / "junk.ply").write_text("not a ply")
    with pytest.raises(MeshError, match="junk.ply: no vertices read"):
        read_mesh(tmp_path / "junk.ply")


def test_surface_samples_lie_on_the_box():
    pts, normals, colors = sample_surface(box_mesh(), 500, np.random.default_rng(0))
    half = np.array([0.05, 0.03, 0.02])
    on_face = np.isclose(np.abs(pts), half, atol=1e-9)
    assert on_face.any(axis=1).all()
    assert np.allclose(np.abs(normals[on_face.argmax(axis=1) == 0, 0]), 1)
    assert colors.shape == (500, 3)
