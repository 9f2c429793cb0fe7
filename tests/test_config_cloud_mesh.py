import warnings

import numpy as np
import pytest
from conftest import box_mesh

from pointvotenet.config import Config, load_config, preset, save_config
from pointvotenet.errors import ConfigError, InputError, MeshError, UnitsError
from pointvotenet.io.cloud import PointCloud, depth_to_cloud, read_cloud, write_cloud
from pointvotenet.io.mesh import read_mesh, sample_surface, write_mesh
from pointvotenet.io.units import UnitsWarning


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
    (tmp_path / "bad3.yaml").write_text("name: fast\nproposal:\n  prescreen_points: 256\n")
    with pytest.raises(ConfigError, match=r"prescreen_points \(256\) must be fewer than the points the anchors are scored on \(256\)"):
        load_config(tmp_path / "bad3.yaml")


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


def _ascii_pcd(path, points, viewpoint="0 0 0 1 0 0 0"):
    header = ["VERSION 0.7", "FIELDS x y z", "SIZE 4 4 4", "TYPE F F F", "COUNT 1 1 1", f"WIDTH {len(points)}",
              "HEIGHT 1", f"VIEWPOINT {viewpoint}", f"POINTS {len(points)}", "DATA ascii"]
    path.write_text("\n".join(header + [" ".join(f"{v:.6f}" for v in p) for p in points]) + "\n")


def test_scene_cloud_comes_into_the_camera_frame_of_its_viewpoint(tmp_path):
    from scipy.spatial.transform import Rotation

    from pointvotenet.geometry.transforms import apply, make_transform
    from pointvotenet.io.cloud import read_scene_cloud

    rng = np.random.default_rng(0)
    points_cam = rng.uniform(-0.2, 0.2, (200, 3)) + [0, 0, 1.0]
    q = Rotation.from_euler("xyz", [30, -20, 110], degrees=True)  # scipy: (qx, qy, qz, qw)
    T_cloud_cam = make_transform(q.as_matrix(), [0.5, -0.25, 1.5])
    qx, qy, qz, qw = q.as_quat()
    points_cloud = apply(T_cloud_cam, points_cam)
    # A PCD header's VIEWPOINT is the camera pose; millimetres scale its translation too.
    _ascii_pcd(tmp_path / "mm.pcd", points_cloud * 1000, f"500 -250 1500 {qw} {qx} {qy} {qz}")
    cloud, T = read_scene_cloud(tmp_path / "mm.pcd", units="mm")
    assert np.allclose(T, T_cloud_cam, atol=1e-6) and np.allclose(cloud.points, points_cam, atol=1e-5)
    # The identity VIEWPOINT (Open3D's default) means the cloud is in the camera frame.
    _ascii_pcd(tmp_path / "cam.pcd", points_cam)
    cloud, T = read_scene_cloud(tmp_path / "cam.pcd", units="m")
    assert T is None and np.allclose(cloud.points, points_cam, atol=1e-5)
    # A position alone: the camera looks at the centroid, so the cloud lies around its +z axis.
    cloud, T = read_scene_cloud(tmp_path / "cam.pcd", units="m", viewpoint="0,-2,1")
    assert np.allclose(T[:3, 3], [0, -2, 1])
    assert np.allclose(cloud.points.mean(axis=0)[:2], 0, atol=1e-9) and cloud.points[:, 2].min() > 1.5
    for bad, message in [("1,2", "expected a viewpoint"), ("0,0,0,2,0,0,0", "not of unit length"),
                         ("0,0,5,1,0,0,0", "no point lies in front")]:
        with pytest.raises(InputError, match=message):
            read_scene_cloud(tmp_path / "cam.pcd", units="m", viewpoint=bad)
    # write_cloud stores the viewpoint in a binary PCD (here in mm) for read_scene_cloud.
    write_cloud(PointCloud(points_cloud, np.full((200, 3), 0.5)), tmp_path / "binary.pcd", "mm", T_cloud_cam)
    cloud, T = read_scene_cloud(tmp_path / "binary.pcd", units="mm")
    assert np.allclose(T, T_cloud_cam, atol=1e-9) and np.allclose(cloud.points, points_cam, atol=1e-6)
    assert np.allclose(cloud.colors, 0.5, atol=1e-2)
    with pytest.raises(MeshError, match="only be stored in a .pcd"):
        write_cloud(cloud, tmp_path / "x.ply", T_cloud_cam=T_cloud_cam)
    _ascii_pcd(tmp_path / "bad.pcd", points_cam, "0 0 0")
    with pytest.raises(InputError, match="bad.pcd: expected 'VIEWPOINT"):
        read_scene_cloud(tmp_path / "bad.pcd", units="m")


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


def test_truncated_or_unparsable_ply_is_refused_not_read_as_zeros(tmp_path):
    from conftest import box_mesh

    from pointvotenet.errors import MeshError
    from pointvotenet.io.cloud import PointCloud, read_cloud, write_cloud
    from pointvotenet.io.mesh import read_mesh, write_mesh

    rng = np.random.default_rng(0)
    cloud = tmp_path / "scene.ply"
    write_cloud(PointCloud(rng.uniform(0.2, 1.0, (5000, 3))), cloud)
    assert len(read_cloud(cloud, units="m")) == 5000
    data = cloud.read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(data[: len(data) * 2 // 5])
    with pytest.raises(MeshError, match="cut.ply: truncated"):
        read_cloud(cut, units="m")
    mesh = tmp_path / "box.ply"
    write_mesh(box_mesh(), mesh, units="mm")
    data = mesh.read_bytes()
    (tmp_path / "box_cut.ply").write_bytes(data[: len(data) - 40])
    with pytest.raises(MeshError, match="box_cut.ply"):
        read_mesh(tmp_path / "box_cut.ply", units="mm")
    text = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (tmp_path / "inf.ply").write_text(text + "0.1 0.2 0.5\n0.2 0.2 0.5\ninf 0.2 0.5\n0.3 0.3 0.5\n")
    with pytest.raises(MeshError, match="inf.ply: vertex row 3 of 4 is not 3 finite numbers"):
        read_cloud(tmp_path / "inf.ply", units="m")
    (tmp_path / "short.ply").write_text(text + "0.1 0.2 0.5\n0.2 0.2 0.5\n")
    with pytest.raises(MeshError, match="short.ply: vertex row 3 of 4"):
        read_cloud(tmp_path / "short.ply", units="m")


def test_calibration_settings_of_older_configs_move_to_their_section():
    from pointvotenet.config import from_dict, to_dict

    old = to_dict(preset("fast"))
    del old["calibration"]
    old["verification"].update(calibration_error_diameter=0.2, calibration_margin=3.0, calibration_absent_frames=16)
    config = from_dict(old)
    assert (config.calibration.error_diameter, config.calibration.margin, config.calibration.absent_frames) == (0.2, 3.0, 16)
    assert "calibration_margin" not in to_dict(config)["verification"]
    assert "calibration_margin" in old["verification"]  # the caller's dict is left as it was


def test_retired_config_keys_are_dropped_or_refused():
    from pointvotenet.config import from_dict

    config = from_dict({"name": "fast", "anchors": {"subset_oversample": 4.0}, "icp": {"point_to_plane": False}})
    assert config.name == "fast" and not hasattr(config.icp, "point_to_plane")
    with pytest.raises(ConfigError, match="icp.point_to_plane"):
        from_dict({"icp": {"point_to_plane": True}}, "old.yaml")
    # The colour changes of training measured and removed: a run trained without them loads, one with them is named.
    old = {"colour_brightness_sigma": 0.0, "colour_channel_sigma": 0.0, "colour_saturation_min": 1.0,
           "colour_saturation_max": 1.0, "colour_borrow_fraction": 0.0}
    assert not hasattr(from_dict({"training": old}).training, "colour_borrow_fraction")
    with pytest.raises(ConfigError, match=r"training.colour_borrow_fraction: 0.5 is no longer available \(only 0.0\)"):
        from_dict({"training": old | {"colour_borrow_fraction": 0.5}}, "old.yaml")

