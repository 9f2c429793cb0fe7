"""Evaluation (ADD/ADD-S, MSSD/MSPD, missing frames), the classical peers, overlays, benchmark and demo."""
import json
import subprocess
import sys

import numpy as np
import pytest

from pointvotenet.config import preset
from pointvotenet.errors import InputError, PointVoteNetError
from pointvotenet.evaluation.add_recall import evaluate
from pointvotenet.evaluation.metrics import mspd_error, mssd_error
from pointvotenet.geometry.transforms import axis_angle_to_matrix, make_transform
from pointvotenet.io.bop import BopDataset
from pointvotenet.io.results import PoseRow, read_bop_csv, write_bop_csv


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pointvotenet.cli", *map(str, args)], capture_output=True, text=True)


def test_mssd_and_mspd_on_hand_computed_cases():
    points = np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.05, 0], [0, -0.05, 0]])
    T_gt = make_transform(np.eye(3), [0, 0, 1.0])
    shifted = make_transform(np.eye(3), [0.003, 0.004, 1.0])
    identity = np.eye(4)[None]
    assert mssd_error(shifted, T_gt, points, identity) == pytest.approx(0.005)
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    assert mspd_error(shifted, T_gt, points, identity, K) == pytest.approx(0.5)  # 5 mm at 1 m, f = 100 px
    flip = make_transform(axis_angle_to_matrix([0, 0, 1], np.pi), np.zeros(3))
    flipped = T_gt @ flip
    assert mssd_error(flipped, T_gt, points, identity) == pytest.approx(0.2)
    assert mssd_error(flipped, T_gt, points, np.stack([np.eye(4), flip])) == pytest.approx(0.0, abs=1e-12)


def test_evaluation_counts_missing_frames_as_failures(tiny_bop):
    ds = BopDataset(tiny_bop)
    gt = {f.im_id: f.instances[0].T_cam_model for f in ds.frames("test")}
    flip = make_transform(axis_angle_to_matrix([0, 0, 1], np.pi), np.zeros(3))  # the box's declared symmetry
    # Frame 0: the pose under the symmetry (right by ADD-S); frame 1: no estimate at all.
    rows = [PoseRow(0, 0, 1, 0.9, gt[0] @ flip, 2.0)]
    result = evaluate(ds, rows, "test", thresholds=(0.1, 0.5))
    score = result.objects[1]
    assert (score.metric, score.n, score.detected) == ("adds", 2, 1)
    assert score.recall == {0.1: 0.5, 0.5: 0.5} and result.mean_recall == 0.5
    # ADD-S over the box's 8 vertices under its symmetry: exactly right; on a surface sample
    # only the sample spacing remains.
    assert score.mean_error_mm == pytest.approx(0.0, abs=1e-9)
    sampled = evaluate(ds, rows, "test", surface_samples=2000).objects[1].mean_error_mm
    assert 0.0 < sampled < 3.0
    assert result.median_time_s == 2.0
    # A wrong pose (20 cm off, the diameter is 12 cm) in frame 1 is detected but not correct.
    first_error = score.mean_error_mm
    rows.append(PoseRow(0, 1, 1, 0.5, make_transform(np.eye(3), [0.2, 0, 0]) @ gt[1], 4.0))
    result = evaluate(ds, rows, "test")
    assert (result.objects[1].detected, result.objects[1].recall[0.1]) == (2, 0.5)
    assert result.objects[1].mean_error_mm > (first_error + 100.0) / 2  # the box is 10 cm long: no overlap
    assert result.median_time_s == 3.0
    data = result.to_json()
    assert set(data) >= {"objects", "mean_recall", "median_time_s"}
    assert {k: data["objects"]["1"][k] for k in ("recall", "n", "metric")} == {"recall": 0.5, "n": 2, "metric": "adds"}
    only_first = evaluate(ds, rows, "test", im_ids=[0])
    assert (only_first.objects[1].n, only_first.objects[1].recall[0.1]) == (1, 1.0)
    assert only_first.median_time_s == 2.0  # frame 1's 4 s lies outside the selection
    with pytest.raises(InputError, match="no annotated instance"):
        evaluate(ds, rows, "test", min_visib=0.9)  # the fixture's instances are 50 % visible
    with pytest.raises(PointVoteNetError, match="object 7 is not in models_info.json"):
        evaluate(ds, rows, "test", object_ids=[7])


def test_cli_evaluate_prints_a_table_and_writes_json(tiny_bop, tmp_path):
    ds = BopDataset(tiny_bop)
    T = ds.frame("test", 0, 0).instances[0].T_cam_model
    write_bop_csv(tmp_path / "r.csv", [PoseRow(0, 0, 1, 1.0, T, 0.5)])
    result = _cli("evaluate", tiny_bop, tmp_path / "r.csv", "--json", tmp_path / "e.json")
    assert result.returncode == 0, result.stderr[-1500:]
    assert "ADD-S" in result.stdout and "50.0" in result.stdout
    data = json.loads((tmp_path / "e.json").read_text())
    assert data["objects"]["1"]["recall"] == 0.5 and data["mean_recall"] == 0.5 and data["median_time_s"] == 0.5
    bad = _cli("evaluate", tiny_bop, tmp_path / "missing.csv")
    assert bad.returncode == 1 and "results file not found" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("name", ["ppf", "fpfh"])
def test_classical_peers_find_a_lone_object(lone_drill, name):
    from pointvotenet.evaluation.baselines import make_peer
    from pointvotenet.evaluation.metrics import add_error
    from pointvotenet.io.mesh import sample_surface

    if name == "ppf":
        cv2 = pytest.importorskip("cv2", reason="the ppf peer needs opencv-contrib-python ([baselines] extra)")
        if not hasattr(cv2, "ppf_match_3d"):
            pytest.skip("OpenCV without the contrib surface_matching module")
    ds = BopDataset(lone_drill)
    info = ds.object(5)
    mesh = ds.load_model(5)
    peer = make_peer(name, mesh, info.diameter_m)
    points = sample_surface(mesh, 500, np.random.default_rng(0))[0]
    frame = ds.frame("test", 0, 0)
    hypotheses = peer.estimate_frame(frame)
    assert hypotheses and hypotheses[0].l_geometric <= hypotheses[-1].l_geometric
    assert add_error(hypotheses[0].T_cam_model, frame.instances[0].T_cam_model, points) < 0.1 * info.diameter_m



def test_peer_model_normals_are_unit_where_a_thin_part_cancels_them():
    from pointvotenet.evaluation.baselines import make_peer
    from pointvotenet.synth.shapes import box

    plate = box((0.16, 0.08, 0.004), subdivisions=8)  # 4 mm thick: its voxels hold both faces
    peer = make_peer("fpfh", plate, plate.diagonal)
    assert len(peer.model_points) == len(peer.model_normals) > 10
    assert np.allclose(np.linalg.norm(peer.model_normals, axis=1), 1.0)

def test_cli_baseline_and_benchmark_share_frames(lone_drill, tmp_path):
    out = tmp_path / "fpfh.csv"
    result = _cli("baseline", "fpfh", lone_drill, "--object", 5, "--out", out)
    assert result.returncode == 0, result.stderr[-1500:]
    assert {(r.scene_id, r.obj_id) for r in read_bop_csv(out)} == {(0, 5), (1, 5)}
    bad = _cli("baseline", "sift", lone_drill, "--object", 5, "--out", out)
    assert bad.returncode == 2 and "unknown method 'sift'" in bad.stderr


def test_benchmark_table_compares_methods_on_the_same_frames(tiny_synth, tiny_run, tmp_path):
    result = _cli("benchmark", tiny_synth, "--object", 1, "--run", tiny_run, "--split", "train",
                  "--methods", "pointvotenet,fpfh", "--max-frames", 2, "--out-dir", tmp_path)
    assert result.returncode == 0, result.stderr[-1500:]
    assert "PointVoteNet" in result.stdout and "FPFH+RANSAC (Open3D)" in result.stdout and "1.0x" in result.stdout
    summary = json.loads((tmp_path / "benchmark.json").read_text())
    assert summary["frames"] == 2 and set(summary["methods"]) == {"pointvotenet", "fpfh"}
    for method in summary["methods"].values():
        assert method["objects"]["1"]["n"] >= 2  # both methods scored on the same targets
    assert (tmp_path / "fpfh.csv").is_file()
    wrong = _cli("benchmark", tiny_synth, "--object", 4, "--run", tiny_run, "--split", "train", "--methods", "pointvotenet")
    assert wrong.returncode == 1 and "the run is for object 1, not 4" in wrong.stderr


def test_render_draws_estimate_and_truth(tiny_bop, tmp_path):
    from pointvotenet.evaluation.viz import ESTIMATE_COLOUR, TRUTH_COLOUR
    from pointvotenet.io.images import read_rgb

    ds = BopDataset(tiny_bop)
    T = ds.frame("test", 0, 0).instances[0].T_cam_model
    write_bop_csv(tmp_path / "r.csv", [PoseRow(0, 0, 1, 1.0, make_transform(np.eye(3), [0.03, 0, 0]) @ T, 0.5)])
    result = _cli("render", tmp_path / "r.csv", tiny_bop, tmp_path / "pics")
    assert result.returncode == 0, result.stderr[-1500:]
    image = read_rgb(tmp_path / "pics" / "000000_000000.png")
    for colour in (ESTIMATE_COLOUR, TRUTH_COLOUR):
        assert np.all(image == colour, axis=2).sum() > 10
    assert sorted(p.name for p in (tmp_path / "pics").iterdir()) == ["000000_000000.png", "000000_000001.png"]


def test_demo_runs_the_whole_pipeline(tmp_path):
    from pointvotenet.demo import DemoSettings, run_demo

    settings = DemoSettings(objects=(5,), train_scenes=2, train_frames=2, test_scenes=1, test_frames=2, absent_scenes=1,
                            epochs=1)
    lines = []
    result = run_demo(tmp_path / "demo", settings, cache_dir=None, log=lines.append)
    assert [line[:5] for line in lines if line.startswith("[")] == ["[1/5]", "[2/5]", "[3/5]", "[4/5]", "[5/5]"]
    assert "holding object 1 in their place" in lines[0]  # the mug stands in for the drill
    absent = BopDataset(tmp_path / "demo" / "absent")
    assert result.absent_frames == 2 and sorted(absent.objects) == [1]
    assert all(i.obj_id == 1 for f in absent.frames("test") for i in f.instances)
    assert set(result.false_poses) == {5} and 0 <= result.false_poses[5] <= 2
    data = json.loads(result.evaluation_json.read_text())
    assert data["objects"]["5"]["n"] == 2 and data["objects"]["5"]["metric"] == "add"
    assert len(list(result.overlays_dir.glob("*.png"))) == 2
    assert all(r.obj_id == 5 for r in read_bop_csv(result.results_csv))
    with pytest.raises(InputError, match="unknown built-in object"):
        run_demo(tmp_path / "bad", DemoSettings(objects=(42,)), log=lines.append)


def test_the_demo_trains_its_own_schedule_on_the_preset():
    from pointvotenet.demo import DemoSettings

    training = DemoSettings().training_config().training
    assert (training.epochs, training.decay_epochs) == (5, 2)
    assert training.learning_rate == preset("fast").training.learning_rate
    short = DemoSettings(epochs=1).training_config().training  # one epoch at least at the full rate
    assert (short.epochs, short.decay_epochs) == (1, 0)
    own = DemoSettings(epochs=None, decay_epochs=None).training_config().training
    assert (own.epochs, own.decay_epochs) == (preset("fast").training.epochs, preset("fast").training.decay_epochs)


def test_the_demo_command_ends_with_what_to_do_next(tmp_path):
    from typer.testing import CliRunner

    from pointvotenet.cli import app

    out = tmp_path / "demo"
    result = CliRunner().invoke(app, ["demo", "--out", str(out), "--train-scenes", "2", "--test-scenes", "1",
                                      "--absent-scenes", "1", "--epochs", "1", "--cache-dir", str(tmp_path / "cache")])
    assert result.exit_code == 0, result.output
    assert "false poses in the 2 frames without the learnt objects: object 6: " in result.output
    assert "held-out targets right), median" in result.output
    assert f"pictures: {out / 'overlays'}/" in result.output
    assert result.output.strip().splitlines()[-1].startswith("next, your own object: pointvotenet synth data/mine")
