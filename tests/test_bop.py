import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import K_SMALL

from pointvotenet.errors import DatasetError, ImageError, InputError
from pointvotenet.io.bop import BopDataset


def test_reader_reads_written_dataset_in_metres(tiny_bop):
    ds = BopDataset(tiny_bop)
    assert ds.splits() == ["test"]
    assert ds.scene_ids("test") == [0]
    assert ds.frame_ids("test", 0) == [0, 1]
    obj = ds.object(1)
    assert obj.diameter_m == pytest.approx(np.sqrt(0.1**2 + 0.06**2 + 0.04**2), rel=1e-6)
    assert obj.size_m == pytest.approx([0.1, 0.06, 0.04])
    assert len(obj.symmetries_discrete) == 1 and obj.symmetric
    frame = ds.frame("test", 0, 1)
    assert frame.camera.K == pytest.approx(K_SMALL)
    inst = frame.instances[0]
    assert inst.obj_id == 1 and inst.visib_fract == 0.5
    assert inst.T_cam_model[:3, 3] == pytest.approx([0.01, 0.0, 0.75])
    depth = frame.depth_m()
    assert depth.shape == (48, 64) and depth[10, 10] == pytest.approx(0.81)
    assert (depth[:5] == 0).all()
    assert frame.rgb().shape == (48, 64, 3)
    assert frame.mask_visib(0).sum() == 150
    cloud = frame.cloud()
    assert len(cloud) == 43 * 64 and cloud.colors.shape == (43 * 64, 3)
    mesh = ds.load_model(1)
    assert mesh.vertices.max() == pytest.approx(0.05, rel=1e-5)  # written in mm, read in m
    assert mesh.vertex_colors is not None


def test_writer_uses_bop_units_and_keys(tiny_bop):
    gt = json.loads((tiny_bop / "test/000000/scene_gt.json").read_text())
    assert gt["1"][0]["cam_t_m2c"] == pytest.approx([10.0, 0.0, 750.0])
    assert len(gt["1"][0]["cam_R_m2c"]) == 9
    info = json.loads((tiny_bop / "models/models_info.json").read_text())
    assert info["1"]["size_x"] == pytest.approx(100.0)
    assert np.reshape(info["1"]["symmetries_discrete"][0], (4, 4))[0, 0] == -1
    cam = json.loads((tiny_bop / "test/000000/scene_camera.json").read_text())
    assert cam["0"]["depth_scale"] == 1.0
    raw = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(tiny_bop / "test/000000/depth/000000.png"))
    assert raw[10, 10] == 800  # millimetres at depth_scale 1


def test_reader_on_hand_written_tree(tmp_path):
    """The reader follows the BOP layout, not just our writer: a tree written by hand."""
    root = tmp_path / "hand"
    (root / "models").mkdir(parents=True)
    (root / "models/models_info.json").write_text(json.dumps({"3": {
        "diameter": 100.0, "min_x": -10, "min_y": -20, "min_z": -30, "size_x": 20, "size_y": 40, "size_z": 60,
        "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 5]}]}}))
    scene = root / "train" / "000007"
    scene.mkdir(parents=True)
    (scene / "scene_camera.json").write_text(json.dumps({"4": {"cam_K": K_SMALL.reshape(-1).tolist(), "depth_scale": 0.1}}))
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    (scene / "scene_gt.json").write_text(json.dumps({"4": [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": [1, 2, 900], "obj_id": 3}]}))
    ds = BopDataset(root)
    obj = ds.object(3)
    assert obj.diameter_m == pytest.approx(0.1)
    axis, offset = obj.symmetries_continuous[0]
    assert axis == pytest.approx([0, 0, 1]) and offset == pytest.approx([0, 0, 0.005])
    frame = ds.frame("train", 7, 4)
    assert frame.camera.depth_scale == 0.1
    assert frame.instances[0].T_cam_model[:3, :3] == pytest.approx(R)
    assert frame.instances[0].T_cam_model[:3, 3] == pytest.approx([0.001, 0.002, 0.9])
    assert frame.instances[0].visib_fract is None and frame.rgb_path is None


def test_missing_dataset_folder(tmp_path):
    with pytest.raises(DatasetError, match="dataset folder not found"):
        BopDataset(tmp_path / "nope")


def test_missing_json_key_names_file_and_key(tiny_bop):
    path = tiny_bop / "test/000000/scene_gt.json"
    data = json.loads(path.read_text())
    del data["0"][0]["cam_t_m2c"]
    path.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"scene_gt.json: missing key 'cam_t_m2c'"):
        BopDataset(tiny_bop).frame("test", 0, 0)


def test_missing_models_info(tiny_bop):
    (tiny_bop / "models/models_info.json").unlink()
    with pytest.raises(DatasetError, match="models_info.json: file not found"):
        _ = BopDataset(tiny_bop).objects


def test_unknown_object_and_split(tiny_bop):
    ds = BopDataset(tiny_bop)
    with pytest.raises(DatasetError, match="object 9 is not in models_info.json"):
        ds.object(9)
    with pytest.raises(DatasetError, match="split 'val' not found"):
        ds.scene_ids("val")


def test_image_size_must_match_intrinsics(tiny_bop):
    path = tiny_bop / "test/000000/scene_camera.json"
    data = json.loads(path.read_text())
    data["0"]["cam_K"][2] = 325.0  # cx of a 640-wide camera, but images are 64 wide
    path.write_text(json.dumps(data))
    with pytest.raises(ImageError, match="image is 64x48 but the intrinsics"):
        BopDataset(tiny_bop).frame("test", 0, 0).depth_m()


def test_all_zero_depth_is_an_error(tiny_bop):
    from pointvotenet.io.images import write_image

    write_image(tiny_bop / "test/000000/depth/000000.png", np.zeros((48, 64), np.uint16))
    with pytest.raises(InputError, match="000000.png: depth image has no valid pixel"):
        BopDataset(tiny_bop).frame("test", 0, 0).cloud()


def test_corrupt_png_is_an_error(tiny_bop):
    (tiny_bop / "test/000000/rgb/000000.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ImageError, match="000000.png: cannot decode the image"):
        BopDataset(tiny_bop).frame("test", 0, 0).rgb()


def test_writer_resumes_scene(tiny_bop):
    from pointvotenet.io.bop import BopSceneWriter

    writer = BopSceneWriter(tiny_bop, "test", 0)
    assert writer.has_frame(0) and writer.has_frame(1) and not writer.has_frame(2)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pointvotenet.cli", *map(str, args)], capture_output=True, text=True)


def test_cli_info_summarises(tiny_bop):
    result = _cli("info", tiny_bop)
    assert result.returncode == 0, result.stderr
    assert "test" in result.stdout and "1 discrete" in result.stdout


def test_cli_error_is_one_line_without_traceback(tmp_path):
    result = _cli("info", tmp_path / "missing")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0
    assert "dataset folder not found" in result.stderr


def test_cli_version_and_help():
    assert _cli("--version").stdout.startswith("pointvotenet ")
    assert "info" in _cli("--help").stdout


def test_depth_image_of_another_size_than_the_datasets_camera_is_refused(tiny_synth, tmp_path):
    import shutil

    from PIL import Image

    from pointvotenet.errors import ImageError

    copy = tmp_path / "ds"
    shutil.copytree(tiny_synth, copy)
    frame = BopDataset(copy).frame("train", 0, 0)
    assert frame.depth_m().shape == (120, 160)
    Image.fromarray(np.full((130, 170), 8000, np.uint16)).save(frame.depth_path)
    with pytest.raises(ImageError, match="image is 170x130 but the dataset's camera.json says 160x120"):
        BopDataset(copy).frame("train", 0, 0).depth_m()
