"""Training: labels, symmetry reduction, example generation, the trainer, checkpoints, DDP."""
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import box_mesh
from scipy.spatial import cKDTree

from pointvotenet.config import preset
from pointvotenet.errors import DatasetError, InputError
from pointvotenet.geometry.features import SceneCloud
from pointvotenet.geometry.symmetry import symmetry_transforms
from pointvotenet.geometry.transforms import apply, make_transform
from pointvotenet.io.mesh import Mesh
from pointvotenet.model.keypoints import build_object_model
from pointvotenet.synth.shapes import box, cylinder
from pointvotenet.training.training_data import instance_examples, label_scene


def _model(mesh: Mesh, symmetries=None):
    S = symmetries if symmetries is not None else np.eye(4)[None]
    return build_object_model(1, mesh, mesh.diagonal, S, 0.025, 20000, np.random.default_rng(0))


def test_labels_foreground_background_and_discarded_band():
    model = _model(box_mesh((0.1, 0.1, 0.1)))
    T = make_transform(np.eye(3), [0.0, 0.0, 0.8])
    rng = np.random.default_rng(1)
    on_surface = apply(T, model.surface_points[rng.choice(len(model.surface_points), 500, replace=False)])
    # Points 1.5 cm in front of the face at z = 0.75 (the band) and a wall 10 cm behind.
    band = np.column_stack([rng.uniform(-0.04, 0.04, (200, 2)), np.full(200, 0.75 - 0.015)])
    wall = np.column_stack([rng.uniform(-0.3, 0.3, (300, 2)), np.full(300, 0.95)])
    points = np.concatenate([on_surface, band, wall])
    scene = SceneCloud(points, np.tile([0, 0, -1.0], (len(points), 1)), np.zeros(len(points)), None)
    seg = label_scene(scene, model, [T], 0.01, 0.02)
    assert seg.foreground[:500].all() and (seg.labels[:500] >= 1).all()
    assert not seg.keep[500:700].any()  # the 1-2 cm band is dropped
    assert seg.keep[700:].all() and (seg.labels[700:] == 0).all()
    # Foreground labels are the nearest keypoint's.
    nearest = cKDTree(model.surface_points).query(model.surface_points[:50])[1]
    assert (model.surface_labels[nearest] == model.label_points(model.surface_points[:50])).all()


def test_symmetry_reduction_collapses_a_cylinder_onto_its_profile():
    mesh = cylinder(0.04, 0.12, segments=64)
    S = symmetry_transforms([], [(np.array([0, 0, 1.0]), np.zeros(3))], 5.0)
    plain, reduced = _model(mesh), _model(mesh, S)
    assert reduced.num_keypoints <= plain.num_keypoints / 4
    # Representatives lie on one meridian: all at (nearly) the same azimuth.
    ring = reduced.keypoints[np.linalg.norm(reduced.keypoints[:, :2], axis=1) > 0.02]
    azimuth = np.arctan2(ring[:, 1], ring[:, 0])
    assert np.ptp(azimuth) < np.deg2rad(20)
    # Points on the same ring (same z, radius) but other angles share a label.
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring_points = np.column_stack([0.04 * np.cos(angles), 0.04 * np.sin(angles), np.full(12, 0.0301)])
    assert len(np.unique(reduced.label_points(ring_points))) == 1


def test_symmetry_reduction_of_a_two_fold_box():
    mesh = box((0.16, 0.1, 0.06), subdivisions=6)
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    plain, reduced = _model(mesh), _model(mesh, symmetry_transforms([flip], []))
    assert reduced.num_keypoints < 0.7 * plain.num_keypoints  # half, plus cut voxels at the region border
    p = reduced.surface_points
    same = reduced.label_points(p) == reduced.label_points(apply(flip, p))
    assert same.mean() > 0.9


def test_instance_examples_counts_and_shapes():
    config = preset("paper")
    config.sampling.num_points = 128
    model = _model(box_mesh((0.1, 0.08, 0.06)))
    rng = np.random.default_rng(2)
    T = make_transform(np.eye(3), [0.0, 0.0, 0.8])
    visible = model.surface_points[model.surface_points[:, 2] < -0.029]
    table = np.column_stack([rng.uniform(-0.5, 0.5, (20000, 2)), np.full(20000, 0.84)])  # just behind the box
    points = np.concatenate([apply(T, visible), table])
    colors = rng.random((len(points), 3))
    scene = SceneCloud(points, np.tile([0, 0, -1.0], (len(points), 1)), np.zeros(len(points)), colors)
    seg = label_scene(scene, model, [T], 0.01, 0.02)
    ex = instance_examples(scene, seg, model, config.training, config.sampling, True, rng)
    assert ex.features.shape == (110, 128, 10) and ex.labels.shape == (110, 128)
    assert (ex.classes == 1).sum() == 60 and (ex.classes == 0).sum() == 50
    counts = np.bincount(ex.kinds, minlength=6)
    assert counts.tolist() == [20, 20, 10, 20, 20, 20]
    assert np.allclose(ex.features[:, :, :3].mean(axis=1), 0, atol=1e-4)  # centred
    assert (ex.labels[ex.kinds == 1] == 0).all() and (ex.labels[ex.kinds == 4] > 0).all()
    assert (ex.labels[ex.kinds == 0] > 0).any(axis=1).all()


def test_positive_samples_that_miss_a_sliver_of_object_give_no_warning_and_no_empty_example():
    """An object seen as a few points among many: some positive sphere samples hold none of
    them; the background-swap and no-background examples are built from those that do."""
    import warnings

    config = preset("paper")
    config.sampling.num_points = 32
    model = _model(box_mesh((0.1, 0.08, 0.06)))
    rng = np.random.default_rng(4)
    T = make_transform(np.eye(3), [0.0, 0.0, 0.8])
    sliver = apply(T, model.surface_points[model.surface_points[:, 2] < -0.029][:4])  # four points of one face
    table = np.column_stack([rng.uniform(-0.4, 0.4, (30000, 2)), np.full(30000, 0.8)])  # 3 cm behind the face
    points = np.concatenate([sliver, table])
    scene = SceneCloud(points, np.tile([0, 0, -1.0], (len(points), 1)), np.zeros(len(points)), None)
    seg = label_scene(scene, model, [T], 0.01, 0.02)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "mean of empty slice" included
        ex = instance_examples(scene, seg, model, config.training, config.sampling, False, rng)
    assert np.isfinite(ex.features).all()
    assert (ex.labels[ex.kinds == 4] > 0).all()  # no-background positives: object points only


def _tiny_config(epochs=3):
    c = preset("cpu")
    c.sampling.num_points = 64
    c.network.encoder_widths = (16, 16, 32)
    c.network.classifier_widths = (16,)
    c.network.segmenter_widths = (16,)
    c.training.positives_per_instance = c.training.easy_negatives_per_instance = 6
    c.training.hard_negatives_per_instance = 3
    c.training.background_swap_positives = c.training.no_background_positives = c.training.mixed_background_negatives = 4
    c.training.batch_size = 8
    c.training.learning_rate = 0.01
    c.training.epochs = epochs
    c.training.decay_epochs = 0  # resuming with more epochs then repeats a shorter run's epochs exactly
    c.training.validation_fraction = 0.25
    c.training.point_counts = (16, 64)  # half the batches cut to 16 of their 64 points
    return c


def test_training_lowers_the_loss_and_checkpoints_round_trip(tiny_synth, tmp_path):
    from pointvotenet.model.checkpoint import load_checkpoint
    from pointvotenet.training.train import train

    config = _tiny_config(6)
    config.training.decay_epochs = 2
    result = train(tiny_synth, 1, tmp_path / "run", config, seed=0, cache_dir=tmp_path / "cache",
                   progress=False, log=lambda *_: None)
    losses = [m["loss"] for m in result.metrics]
    assert len(losses) == 6 and losses[-1] < losses[0]
    assert [m["lr"] for m in result.metrics] == pytest.approx([0.01] * 4 + [0.001] * 2)
    assert result.num_val > 0
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt.obj_id == 1 and ckpt.epoch == 6 and ckpt.use_rgb and ckpt.in_channels == 10
    assert ckpt.config == config
    assert ckpt.model.num_keypoints > 10 and ckpt.model.diameter_m == pytest.approx(0.1376, abs=1e-3)
    assert (tmp_path / "run" / "best.pt").is_file() and (tmp_path / "run" / "config.yaml").is_file()
    assert list((tmp_path / "cache").glob("examples_obj000001_*/shard_00000/features.npy"))


def test_training_is_deterministic_and_resumes(tiny_synth, tmp_path):
    from pointvotenet.model.checkpoint import load_checkpoint
    from pointvotenet.training.train import train

    quiet = dict(cache_dir=tmp_path / "cache", progress=False, log=lambda *_: None)
    full = train(tiny_synth, 4, tmp_path / "full", _tiny_config(3), seed=5, **quiet)
    train(tiny_synth, 4, tmp_path / "part", _tiny_config(2), seed=5, **quiet)
    resumed = train(tiny_synth, 4, tmp_path / "part", _tiny_config(2), seed=5, resume=True, epochs=3, **quiet)
    assert [m["epoch"] for m in resumed.metrics] == [1, 2, 3]
    assert resumed.metrics[0]["loss"] == full.metrics[0]["loss"]
    a = load_checkpoint(tmp_path / "full" / "last.pt").state_dict
    b = load_checkpoint(tmp_path / "part" / "last.pt").state_dict
    assert all(np.allclose(a[k].numpy(), b[k].numpy(), atol=1e-5) for k in a)


def test_run_folder_and_dataset_errors(tiny_synth, tmp_path):
    from pointvotenet.training.train import train

    quiet = dict(cache_dir=None, progress=False, log=lambda *_: None)
    train(tiny_synth, 1, tmp_path / "run", _tiny_config(1), **quiet)
    before = (tmp_path / "run" / "last.pt").read_bytes()
    with pytest.raises(InputError, match="holds a checkpoint of object 1, not 4"):
        train(tiny_synth, 4, tmp_path / "run", _tiny_config(1), **quiet)
    with pytest.raises(InputError, match="already holds a training run"):
        train(tiny_synth, 1, tmp_path / "run", _tiny_config(1), **quiet)
    assert (tmp_path / "run" / "last.pt").read_bytes() == before  # nothing overwritten
    with pytest.raises(InputError, match="holds a checkpoint of object 1, not 4"):
        train(tiny_synth, 4, tmp_path / "run", _tiny_config(1), overwrite=True, **quiet)
    again = train(tiny_synth, 1, tmp_path / "run", _tiny_config(1), overwrite=True, **quiet)
    assert [m["epoch"] for m in again.metrics] == [1]
    with pytest.raises(DatasetError, match="object 9 is not in models_info.json"):
        train(tiny_synth, 9, tmp_path / "other", _tiny_config(1), **quiet)
    import json
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny_synth, copy)
    info = json.loads((copy / "models/models_info.json").read_text())
    info["2"] = info["1"]  # a model in the dataset that no frame annotates
    (copy / "models/models_info.json").write_text(json.dumps(info))
    shutil.copy(copy / "models/obj_000001.ply", copy / "models/obj_000002.ply")
    with pytest.raises(DatasetError, match="no annotated instance of object 2"):
        train(copy, 2, tmp_path / "other", _tiny_config(1), **quiet)


def test_ddp_training_with_two_gloo_processes(tiny_synth, tmp_path):
    from pointvotenet.config import save_config
    from pointvotenet.model.checkpoint import load_checkpoint

    save_config(_tiny_config(4), tmp_path / "tiny.yaml")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
           "-m", "pointvotenet.cli", "train", str(tiny_synth), "--object", "1", "--out", str(tmp_path / "ddp"),
           "--config", str(tmp_path / "tiny.yaml"), "--cache-dir", str(tmp_path / "cache")]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    ckpt = load_checkpoint(tmp_path / "ddp" / "last.pt")
    losses = [m["loss"] for m in ckpt.metrics]
    assert ckpt.epoch == 4 and losses[-1] < losses[0]
    assert sorted(p.name for p in (tmp_path / "ddp").glob("*.pt")) == ["best.pt", "last.pt"]
    assert (tmp_path / "ddp" / "calibration.json").is_file()  # calibrated once, by rank 0, after training
    assert ckpt.state_dict["segmenter.1.weight"].shape[0] == ckpt.model.num_keypoints + 1


def test_a_failing_overwrite_leaves_the_old_run_as_it_was(tiny_synth, tmp_path, monkeypatch):
    import pointvotenet.training.train as training
    from pointvotenet.training.train import train

    quiet = dict(cache_dir=None, progress=False, log=lambda *_: None)
    run = tmp_path / "run"
    train(tiny_synth, 1, run, _tiny_config(1), **quiet)
    (run / "calibration.json").write_text('{"max_l_loc": 1e-4, "checkpoint_epoch": 1}\n')
    before = {p.name: p.read_bytes() for p in run.iterdir()}

    def fails_after_writing(*args, **kwargs):  # the new run is complete, then something goes wrong
        raise OSError(28, "No space left on device")

    real = training.TrainResult
    monkeypatch.setattr(training, "TrainResult", fails_after_writing)
    with pytest.raises(OSError, match="No space left"):
        train(tiny_synth, 1, run, _tiny_config(2), overwrite=True, **quiet)
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # nothing set aside is left
    monkeypatch.setattr(training, "TrainResult", real)
    replaced = train(tiny_synth, 1, run, _tiny_config(2), overwrite=True, **quiet)
    assert [m["epoch"] for m in replaced.metrics] == [1, 2] and not (run / "calibration.json").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_one_frame_reports_training_accuracy_as_such(tiny_synth, tmp_path):
    import json
    import shutil

    from pointvotenet.training.train import train

    one = tmp_path / "one"
    shutil.copytree(tiny_synth, one)
    for scene in sorted((one / "train").iterdir())[1:]:
        shutil.rmtree(scene)
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):  # keep frame 0 of scene 0 only
        path = one / "train" / "000000" / name
        data = json.loads(path.read_text())
        path.write_text(json.dumps({"0": data["0"]}))
    logged = []
    with pytest.warns(UserWarning, match="too few to hold one out for validation"):
        result = train(one, 1, tmp_path / "run", _tiny_config(1), cache_dir=None, progress=False, log=logged.append)
    assert result.num_val == 0 and result.metrics[0]["accuracy_on"] == "training"
    assert "train (no validation frame) cls acc" in logged[-1]


def test_cut_points_keeps_a_random_share_of_each_example_centred_again():
    from pointvotenet.training.train import cut_points
    from pointvotenet.training.training_data import Examples

    rng = np.random.default_rng(0)
    features = rng.normal(size=(5, 40, 7)).astype(np.float32)
    features[..., :3] -= features[..., :3].mean(axis=1, keepdims=True)
    labels = np.tile(np.arange(40), (5, 1))  # each point's label is its row: the cut's rows are readable
    batch = Examples(features, labels, np.array([1, 0, 1, 0, 1]), np.zeros(5, np.int64), np.zeros(5, np.int8))
    cut = cut_points(batch, 12, np.random.default_rng(1))
    assert cut.features.shape == (5, 12, 7) and cut.labels.shape == (5, 12)
    assert all(len(set(row)) == 12 for row in cut.labels)  # without replacement
    rows = np.take_along_axis(features, cut.labels[..., None], axis=1)
    assert np.array_equal(cut.features[..., 3:], rows[..., 3:])  # the features of the rows kept
    assert np.allclose(cut.features[..., :3], rows[..., :3] - rows[..., :3].mean(axis=1, keepdims=True), atol=1e-6)
    assert np.abs(cut.features[..., :3].mean(axis=1)).max() < 1e-6
    assert len({tuple(sorted(row)) for row in cut.labels}) == 5  # each example its own share
    assert cut_points(batch, 40, np.random.default_rng(1)) is batch  # all of them: untouched
