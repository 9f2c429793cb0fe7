"""The detector end to end on a tiny synthetic scene with a tiny trained model, and its errors."""
import subprocess
import sys

import numpy as np
import pytest

from pointvotenet.errors import InputError
from pointvotenet.io.bop import BopDataset
from pointvotenet.io.cloud import PointCloud
from pointvotenet.io.results import read_bop_csv


@pytest.mark.parametrize("depth_exponent", [0.0, 2.0])
def test_detector_runs_every_stage(tiny_synth, tiny_run, depth_exponent):
    from pointvotenet.detection.detector import Detector

    detector = Detector(tiny_run)
    detector.config.proposal.min_probability = 0.0  # a 2-epoch model: do not stop at the proposal
    detector.config.verification.depth_exponent = depth_exponent
    detector.config.verification.max_l_loc = float("inf")
    frame = BopDataset(tiny_synth).frame("train", 0, 0)
    result = detector.detect(frame.cloud(), frame.camera.K, (160, 120), max_instances=3, depth_m=frame.depth_m())
    assert set(result.timings) >= {"features", "anchors", "proposal", "segmentation"}
    assert 1 <= len(result.detections) <= 3  # seeded: this frame gives three
    for det in result.detections:
        assert det.object_id == 1 and np.isfinite(det.l_loc) and det.score == pytest.approx(1 / det.l_loc)
        # The depth comparison is made where l_loc reads it, and only there.
        assert (det.depth is not None and det.depth.cells > 0) if depth_exponent else det.depth is None
        R = det.T_cam_model[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) == pytest.approx(1.0)
        assert 0.0 <= det.anchor_score <= 1.0 and det.num_correspondences >= 3
    losses = [d.l_loc for d in result.detections]
    assert losses == sorted(losses)


def test_candidates_are_every_anchors_pose_whatever_its_loss(tiny_synth, tiny_run):
    from pointvotenet.detection.detector import Detector

    detector = Detector(tiny_run)
    detector.config.proposal.min_probability = 0.0
    detector.config.verification.max_l_loc = 1e-30  # no pose passes
    frame = BopDataset(tiny_synth).frame("train", 0, 0)
    depth = frame.depth_m()
    assert detector.detect(frame.cloud(), frame.camera.K, (160, 120), depth_m=depth).detections == []
    detector.config.voting.modes = 1  # the paper: one pose per anchor
    candidates, _ = detector.candidates(frame.cloud(), frame.camera.K, (160, 120), depth, top_k=5, depth_check=True)
    assert 1 <= len(candidates) <= 5 and len({d.anchor_rank for d in candidates}) == len(candidates)
    assert all(0 <= d.anchor_rank < 5 and d.depth is not None for d in candidates)
    detector.config.voting.modes = 2  # the densest pose of each anchor, then at most one more
    two, _ = detector.candidates(frame.cloud(), frame.camera.K, (160, 120), depth, top_k=5, depth_check=True)
    ranks = [d.anchor_rank for d in two]
    assert len(two) > len(candidates)  # seeded: every anchor of this frame has a second mode
    assert ranks == sorted(ranks) and max(ranks.count(r) for r in ranks) <= 2
    firsts = [next(d for d in two if d.anchor_rank == r) for r in sorted(set(ranks))]
    assert [np.allclose(a.T_cam_model, b.T_cam_model) for a, b in zip(firsts, candidates)] == [True] * len(candidates)


def test_detector_rejects_bad_input(tiny_run):
    from pointvotenet.detection.detector import Detector

    detector = Detector(tiny_run)
    with pytest.raises(InputError, match="empty"):
        detector.detect(PointCloud(np.zeros((0, 3))))
    with pytest.raises(InputError, match="looks like millimetres"):
        detector.detect(PointCloud(np.random.default_rng(0).random((100, 3)) * 1000, np.zeros((100, 3))))
    with pytest.raises(InputError, match="trained with RGB"):
        detector.detect(PointCloud(np.random.default_rng(0).random((100, 3)) + [0, 0, 1]))


def test_checkpoint_of_another_version_is_refused(tiny_run, tmp_path):
    import torch

    data = torch.load(tiny_run / "best.pt", weights_only=True)
    data["format_version"] = 99
    torch.save(data, tmp_path / "future.pt")
    from pointvotenet.detection.detector import Detector

    with pytest.raises(InputError, match="checkpoint format 99"):
        Detector(tmp_path / "future.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable PointVoteNet checkpoint"):
        Detector(tmp_path / "junk.pt")


def test_cli_detect_writes_bop_csv(tiny_synth, tiny_run, tmp_path):
    out = tmp_path / "results.csv"
    cmd = [sys.executable, "-m", "pointvotenet.cli", "detect", str(tiny_run), "--dataset", str(tiny_synth),
           "--split", "train", "--scenes", "0", "--out", str(out)]
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-1500:]
    assert "Time per stage" in result.stdout
    rows = read_bop_csv(out)
    assert rows and all(r.scene_id == 0 and r.obj_id == 1 for r in rows)
    bad = subprocess.run(cmd[:5] + ["--cloud", str(tmp_path / "none.ply"), "--out", str(tmp_path / "r.json")],
                         capture_output=True, text=True)
    assert bad.returncode == 1 and "point cloud file not found" in bad.stderr and "Traceback" not in bad.stderr


def test_cli_detect_in_a_cloud_seen_from_a_viewpoint(tiny_synth, tiny_run, tmp_path):
    import json

    from scipy.spatial.transform import Rotation

    from pointvotenet.geometry.transforms import apply, make_transform
    from pointvotenet.io.cloud import write_cloud

    cloud = BopDataset(tiny_synth).frame("train", 0, 0).cloud()
    q = Rotation.from_euler("zyx", [90, 0, 0], degrees=True)
    T_cloud_cam = make_transform(q.as_matrix(), [0.0, 0.0, 0.5])
    write_cloud(cloud, tmp_path / "cam.ply")
    write_cloud(PointCloud(apply(T_cloud_cam, cloud.points), cloud.colors), tmp_path / "world.ply")
    qx, qy, qz, qw = q.as_quat()
    outputs = {}
    for name, extra in [("cam", []), ("world", ["--viewpoint", f"0,0,0.5,{qw},{qx},{qy},{qz}"])]:
        cmd = [sys.executable, "-m", "pointvotenet.cli", "detect", str(tiny_run), "--cloud", str(tmp_path / f"{name}.ply"),
               "--units", "m", "--max-instances", "3", "--out", str(tmp_path / f"{name}.json"), *extra]
        result = subprocess.run(cmd, capture_output=True, text=True)
        assert result.returncode == 0, result.stderr[-1500:]
        outputs[name] = json.loads((tmp_path / f"{name}.json").read_text())
    assert "T_cloud_cam" not in outputs["cam"] and np.allclose(outputs["world"]["T_cloud_cam"], T_cloud_cam)
    # The same scene in the camera frame: the same poses, and each also given in the cloud's frame.
    assert len(outputs["cam"]["detections"]) >= 1
    assert len(outputs["world"]["detections"]) == len(outputs["cam"]["detections"])
    for seen, moved in zip(outputs["cam"]["detections"], outputs["world"]["detections"]):
        assert np.allclose(seen["T_cam_model"], moved["T_cam_model"], atol=1e-6)
        assert np.allclose(moved["T_cloud_model"], T_cloud_cam @ np.array(moved["T_cam_model"]))


def test_scene_without_the_object_gives_no_pose(tiny_run):
    from pointvotenet.detection.detector import Detector

    # An empty table: a plane of 2 mm spacing at 0.8 m. Its spheres are all planar, so the
    # cpu preset's pruning leaves no anchor, and nothing is returned (no wild pose).
    u, v = np.meshgrid(np.arange(-0.3, 0.3, 0.002), np.arange(-0.2, 0.2, 0.002))
    points = np.stack([u.ravel(), v.ravel(), np.full(u.size, 0.8)], axis=1)
    detector = Detector(tiny_run, "cpu")
    result = detector.detect(PointCloud(points, np.full((len(points), 3), 0.5)))
    assert result.detections == [] and "anchors" in result.timings


def test_cli_detect_in_a_cloud_takes_the_cameras_intrinsics(tiny_synth, tiny_run, tmp_path):
    import json

    from pointvotenet.io.cloud import write_cloud

    write_cloud(BopDataset(tiny_synth).frame("train", 0, 0).cloud(), tmp_path / "cam.ply")
    base = [sys.executable, "-m", "pointvotenet.cli", "detect", str(tiny_run), "--cloud", str(tmp_path / "cam.ply"),
            "--units", "m", "--out", str(tmp_path / "out.json")]
    silent = subprocess.run(base, capture_output=True, text=True)
    assert silent.returncode == 0 and "no --intrinsics" in silent.stderr
    (tmp_path / "camera.json").write_text(json.dumps({"fx": 143.0, "fy": 143.0, "cx": 80.0, "cy": 60.0, "width": 160, "height": 120}))
    for given in ("143,143,80,60,160,120", str(tmp_path / "camera.json")):
        result = subprocess.run(base + ["--intrinsics", given], capture_output=True, text=True)
        assert result.returncode == 0 and "no --intrinsics" not in result.stderr, result.stderr[-800:]
    bad = subprocess.run(base + ["--intrinsics", "143,143,500,60,160,120"], capture_output=True, text=True)
    assert bad.returncode == 1 and "principal point inside" in bad.stderr and "Traceback" not in bad.stderr


def test_detect_takes_numpy_arrays_like_a_cloud(tiny_synth, tiny_run):
    from pointvotenet.detection.detector import Detector

    frame = BopDataset(tiny_synth).frame("train", 0, 0)
    cloud = frame.cloud()
    detector = Detector(tiny_run)
    expected = detector.detect(cloud, frame.camera.K, (160, 120))
    K = frame.camera.K
    colors_u8 = np.round(cloud.colors * 255).astype(np.uint8)
    from_arrays = detector.detect(cloud.points, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), (160, 120),
                                  colors=cloud.colors)
    assert len(expected.detections) >= 1
    assert np.allclose(from_arrays.detections[0].T_cam_model, expected.detections[0].T_cam_model)
    assert detector.detect(cloud.points.astype(np.float32), K, (160, 120), colors=colors_u8).detections
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        detector.detect(cloud.points[:, :2], K)
    with pytest.raises(InputError, match="colours"):
        detector.detect(cloud.points, K, colors=cloud.colors[:10])
    with pytest.raises(InputError, match="floats in \\[0, 1\\]"):
        detector.detect(cloud.points, K, colors=cloud.colors * 255)
    with pytest.raises(InputError, match="intrinsics"):
        detector.detect(cloud.points, (0.0, 143.0, 80.0, 60.0), colors=cloud.colors)
    with pytest.warns(UserWarning, match="no intrinsics"):
        detector.detect(cloud.points[:50], colors=cloud.colors[:50])


def test_l_loc_divided_by_the_share_the_depth_image_explains(tiny_synth, tiny_run):
    from pointvotenet.detection.detector import Detector

    frame = BopDataset(tiny_synth).frame("train", 0, 0)
    found = {}
    for exponent in (0.0, 2.0):
        detector = Detector(tiny_run)
        detector.config.proposal.min_probability = 0.0
        detector.config.verification.depth_exponent = exponent
        found[exponent], _ = detector.candidates(frame.cloud(), frame.camera.K, (160, 120), frame.depth_m(),
                                                 depth_check=True)
    assert len(found[0.0]) == len(found[2.0]) > 0
    for plain, divided in zip(found[0.0], found[2.0]):
        assert divided.l_loc == pytest.approx(plain.l_loc / max(plain.depth.explained, 1e-3) ** 2)
