"""Hard negatives mined from the classifier's own false positives (bootstrapping)."""
import numpy as np
import pytest

from pointvotenet.bop import BopDataset
from pointvotenet.config import ConfigError, from_dict, to_dict
from pointvotenet.hard_negatives import MINED, far_false_positives, load_mined
from pointvotenet.layout import ModelSet, RunFolder
from test_training import _tiny_config

QUIET = dict(progress=False, log=lambda *_: None)


def test_far_false_positives_are_far_confident_and_ranked():
    anchors = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.5, 0, 0], [0.6, 0, 0], [0.7, 0, 0], [0.8, 0, 0]])
    logits = np.array([9.0, 8.0, 1.0, 3.0, -2.0, 2.0])
    object_points = np.zeros((1, 3))
    picked = far_false_positives(anchors, logits, object_points, radius=0.1, min_probability=0.5, count=2)
    assert picked.tolist() == [3, 5]  # the two near the object and the one below 0.5 are not taken
    assert far_false_positives(anchors, logits, np.zeros((0, 3)), 0.1, 0.5, 10).tolist() == [0, 1, 3, 5, 2]


def _mining_config(epochs: int = 3, mine_before: int = 2):
    config = _tiny_config(epochs)
    config.training.mine_before_epoch = mine_before
    config.training.mined_min_probability = 0.0  # a tiny network's scores: take every far anchor
    config.training.mined_negatives_per_frame = 5
    return config


def test_training_mines_negatives_off_the_object_and_resumes_with_the_same(tiny_synth, tmp_path):
    from pointvotenet.calibration import read_validation_frames
    from pointvotenet.train import train

    config = _mining_config()
    result = train(tiny_synth, 1, tmp_path / "run", config, seed=0, cache_dir=tmp_path / "cache", **QUIET)
    mined = load_mined(RunFolder(tmp_path / "run").hard_negatives)
    assert 0 < len(mined) <= 5 * 4
    assert (mined.kinds == MINED).all() and (mined.classes == 0).all() and (mined.groups == -1).all()
    assert mined.features.shape[1:] == (config.sampling.num_points, 10)
    assert (mined.labels == 0).mean() > 0.95  # far from the mug: background points
    assert len(read_validation_frames(tmp_path / "run")[1]) == 1  # that frame is not mined
    assert result.num_train + result.num_val > 0
    # Resumed past the mining epoch, the run trains on the stored negatives, not new ones.
    stored = RunFolder(tmp_path / "run").hard_negatives.stat().st_mtime_ns
    train(tiny_synth, 1, tmp_path / "run", config, seed=0, cache_dir=tmp_path / "cache", resume=True, epochs=4, **QUIET)
    assert RunFolder(tmp_path / "run").hard_negatives.stat().st_mtime_ns == stored


def test_a_fresh_run_forgets_the_negatives_an_earlier_network_mined(tiny_synth, tmp_path):
    from pointvotenet.train import train

    run = tmp_path / "run"
    train(tiny_synth, 1, run, _mining_config(), seed=0, cache_dir=None, **QUIET)
    assert RunFolder(run).hard_negatives.is_file()
    train(tiny_synth, 1, run, _tiny_config(1), seed=0, cache_dir=None, overwrite=True, **QUIET)
    assert not RunFolder(run).hard_negatives.is_file()


def test_a_model_set_mines_all_objects_in_one_pass_as_each_would_alone(tiny_synth, tmp_path):
    from pointvotenet.train import train, train_objects

    config = _mining_config()
    train_objects(tiny_synth, [1, 4], tmp_path / "set", config, cache_dir=tmp_path / "cache", calibrate=False, **QUIET)
    models = ModelSet(tmp_path / "set")
    train(tiny_synth, 4, tmp_path / "alone", config, seed=0, cache_dir=tmp_path / "cache", **QUIET)
    together = load_mined(models.run(4).hard_negatives)
    alone = load_mined(RunFolder(tmp_path / "alone").hard_negatives)
    assert len(together) > 0 and len(together) == len(alone)
    assert np.allclose(together.features, alone.features, atol=1e-5)
    assert load_mined(models.run(1).hard_negatives).kinds.tolist() == [MINED] * len(load_mined(models.run(1).hard_negatives))


def test_the_mining_epoch_must_follow_a_trained_one():
    for value in (1, 99):
        data = to_dict(_tiny_config(3))
        data["training"]["mine_before_epoch"] = value
        with pytest.raises(ConfigError, match="mine_before_epoch"):
            from_dict(data)


def test_a_damaged_hard_negative_file_is_named(tmp_path):
    from pointvotenet.errors import InputError

    path = tmp_path / "hard_negatives.npz"
    path.write_bytes(b"not an npz")
    with pytest.raises(InputError, match="hard-negative"):
        load_mined(path)


def test_every_frame_is_mined_but_the_held_out_ones(tiny_synth):
    from pointvotenet.hard_negatives import mine_hard_negatives
    from pointvotenet.dataset_builder import object_model

    dataset = BopDataset(tiny_synth)
    config = _mining_config()
    model = object_model(dataset, 1, config)
    from pointvotenet.network import PointVoteNet

    net = PointVoteNet(10, model.num_keypoints, config.network).eval()
    frames = [(f.scene_id, f.im_id) for f in dataset.frames("train")]
    every = mine_hard_negatives(dataset, "train", {1: net}, {1: model}, {}, config, True, 0, progress=False)[1]
    none = mine_hard_negatives(dataset, "train", {1: net}, {1: model}, {1: set(frames)}, config, True, 0,
                               progress=False)[1]
    assert len(every) > 0 and len(none) == 0
