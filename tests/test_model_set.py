"""Every object at once: shared example building, a resumable model set, one detection pass and
one BOP CSV with one time per image."""
import csv
import subprocess
import sys

import numpy as np
import pytest
from test_training import _tiny_config

from pointvotenet.detection.model_set import ModelSetDetector
from pointvotenet.errors import InputError
from pointvotenet.io.bop import BopDataset
from pointvotenet.layout import ModelSet
from pointvotenet.training.dataset_builder import build_examples, build_examples_for_objects, object_model
from pointvotenet.training.train import train_objects

QUIET = dict(progress=False, log=lambda *_: None)


def test_one_pass_over_the_frames_gives_each_objects_own_examples(tiny_synth, tmp_path):
    ds = BopDataset(tiny_synth)
    config = _tiny_config(1)
    models = {i: object_model(ds, i, config) for i in (1, 4)}
    together = build_examples_for_objects(ds, "train", models, config, True, 0, tmp_path / "cache", progress=False)
    # Two worker processes read and sample the frames: the same examples, in the same order.
    in_workers = build_examples_for_objects(ds, "train", models, config, True, 0, None, progress=False, workers=2)
    for obj_id, model in models.items():
        alone = build_examples(ds, "train", model, config, True, 0, None, progress=False)
        everything = np.arange(len(alone))
        assert len(alone) > 0 and len(in_workers[obj_id]) == len(alone)
        for name in ("features", "labels", "classes", "groups", "kinds"):
            assert np.array_equal(getattr(together[obj_id].batch(everything), name), getattr(alone.batch(everything), name)), (obj_id, name)
            assert np.array_equal(getattr(in_workers[obj_id].batch(everything), name), getattr(alone.batch(everything), name)), (obj_id, name)
    assert len(list((tmp_path / "cache").glob("examples_obj*/shard_00000"))) == 2


@pytest.fixture(scope="module")
def model_set(tiny_synth, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "set"
    train_objects(tiny_synth, [1, 4], out, _tiny_config(1), cache_dir=None, calibrate=False, **QUIET)
    return out


def test_an_object_of_a_model_set_gets_the_network_its_own_training_gives(tiny_synth, model_set, tmp_path):
    """Issue 18's accuracy check by construction: the set trains each object as ``train``
    alone does (same examples, same seeds), so its network is the per-object one."""
    from pointvotenet.model.checkpoint import load_checkpoint
    from pointvotenet.training.train import train

    train(tiny_synth, 4, tmp_path / "alone", _tiny_config(1), cache_dir=None, **QUIET)
    alone = load_checkpoint(tmp_path / "alone" / "last.pt").state_dict
    together = load_checkpoint(ModelSet(model_set).run(4).last).state_dict
    assert alone.keys() == together.keys()
    assert all(np.array_equal(alone[k].numpy(), together[k].numpy()) for k in alone)


def test_model_set_trains_each_object_and_resumes_without_retraining(tiny_synth, model_set):
    runs = ModelSet(model_set).runs()
    assert sorted(runs) == [1, 4] and all(r.best.is_file() for r in runs.values())
    assert ModelSet(model_set).read_manifest()["objects"] == [1, 4]
    stamps = {i: r.last.stat().st_mtime_ns for i, r in runs.items()}
    results = train_objects(tiny_synth, [1, 4], model_set, _tiny_config(1), cache_dir=None, calibrate=False, **QUIET)
    assert results == {1: None, 4: None}
    assert {i: r.last.stat().st_mtime_ns for i, r in runs.items()} == stamps


def test_model_set_grown_one_object_at_a_time_keeps_every_finished_object(tiny_synth, model_set, tmp_path):
    import shutil

    grown = tmp_path / "grown"
    shutil.copytree(model_set, grown)
    shutil.rmtree(grown / "obj_000004")
    manifest = ModelSet(grown).read_manifest()
    ModelSet(grown).write_manifest({**manifest, "objects": [1]})
    train_objects(tiny_synth, [4], grown, _tiny_config(1), cache_dir=None, calibrate=False, **QUIET)
    assert ModelSet(grown).read_manifest()["objects"] == [1, 4]
    assert sorted(ModelSet(grown).runs()) == [1, 4]


def test_model_set_bad_input(tiny_synth, model_set, tmp_path):
    with pytest.raises(InputError, match="has no object 9"):
        train_objects(tiny_synth, [1, 9], tmp_path / "other", _tiny_config(1), cache_dir=None, **QUIET)
    paper = _tiny_config(1)
    paper.name = "paper"
    with pytest.raises(InputError, match="one model set, one preset"):
        train_objects(tiny_synth, [1], model_set, paper, cache_dir=None, **QUIET)


def test_one_detection_pass_shares_the_scene_stage(tiny_synth, model_set):
    together = ModelSetDetector(model_set)
    frame = BopDataset(tiny_synth).frame("train", 0, 0)
    result = together.detect_frame(frame)
    assert sorted(result.detections) == [1, 4]
    assert result.seconds > 0 and result.timings["features"] > 0
    for obj_id, run in ModelSet(model_set).runs().items():
        alone = ModelSetDetector(run.root).detect_frame(frame)
        poses = [d.T_cam_model for d in alone.detections[obj_id]]
        shared = [d.T_cam_model for d in result.detections[obj_id]]
        assert len(poses) == len(shared) and all(np.allclose(a, b) for a, b in zip(poses, shared))


def _detection(obj_id, x):
    from pointvotenet.detection.detector import Detection
    from pointvotenet.geometry.transforms import make_transform

    return Detection(obj_id, make_transform(np.eye(3), [x, 0.0, 0.8]), 1.0, 0.9, 50, 1.0, 0.9, 0.9, 0.002, 0.1, 1e-5)


def test_bop_csv_of_a_model_set_has_one_time_per_image(tmp_path):
    from pointvotenet.detection.model_set import FrameDetections
    from pointvotenet.io.results import read_bop_csv, write_bop_csv

    frames = {(0, 0): FrameDetections({1: [_detection(1, 0.0)], 4: [_detection(4, 0.1), _detection(4, 0.2)]}, seconds=2.5),
              (0, 1): FrameDetections({1: [], 4: [_detection(4, 0.0)]}, seconds=1.25)}
    rows = [r for (scene, im), result in frames.items() for r in result.rows(scene, im)]
    write_bop_csv(tmp_path / "all.csv", rows)
    with open(tmp_path / "all.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert list(table[0]) == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    assert [(r["im_id"], r["obj_id"], r["time"]) for r in table] == [("0", "1", "2.5000"), ("0", "4", "2.5000"),
                                                                      ("0", "4", "2.5000"), ("1", "4", "1.2500")]
    assert all(len(r["R"].split()) == 9 and len(r["t"].split()) == 3 for r in table)
    assert table[1]["t"].split()[0] == "100.0000"  # millimetres, as BOP's load_bop_results reads them
    assert len(read_bop_csv(tmp_path / "all.csv")) == 4


def test_cli_detect_model_set_in_one_pass(tiny_synth, model_set, tmp_path):
    from pointvotenet.io.results import read_bop_csv

    out = tmp_path / "all.csv"
    cmd = [sys.executable, "-m", "pointvotenet.cli", "detect", str(model_set), "--dataset", str(tiny_synth),
           "--split", "train", "--max-l-loc", "inf", "--out", str(out)]
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-1500:]
    assert "of 2 object(s) in 4 frame(s)" in result.stdout
    rows = read_bop_csv(out)
    assert {r.obj_id for r in rows} <= {1, 4}
    per_image: dict[tuple[int, int], set[float]] = {}
    for r in rows:
        per_image.setdefault((r.scene_id, r.im_id), set()).add(r.time_s)
    assert all(len(t) == 1 for t in per_image.values())


def test_a_working_range_leaves_out_what_lies_beyond_it(tiny_synth, model_set, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # ICP on one thread: the runs' poses equal to the bit
    frames = list(BopDataset(tiny_synth).frames("train"))
    farthest = max(float(f.cloud(False).points[:, 2].max()) for f in frames)

    def poses(**options) -> list[bytes]:
        detector = ModelSetDetector(model_set, max_l_loc=np.inf, **options)
        return [d.T_cam_model.tobytes() for f in frames for d in detector.detect_frame(f, max_instances=16).all()]

    everything = poses()
    assert len(everything) >= 4  # several verified poses over the four frames (6 with these tiny networks)
    assert poses(max_depth_m=farthest + 0.01) == everything
    nothing = ModelSetDetector(model_set, max_l_loc=np.inf, max_depth_m=0.01).detect_frame(frames[0])
    assert nothing.detections == {1: [], 4: []}  # an empty range is no pose, not an error
    with pytest.raises(InputError, match="max_depth_m must be positive"):
        ModelSetDetector(model_set, max_depth_m=0.0)


def test_object_workers_give_the_poses_and_candidates_of_one_process(tiny_synth, model_set):
    import multiprocessing

    frames = list(BopDataset(tiny_synth).frames("train"))
    here = ModelSetDetector(model_set, max_l_loc=np.inf)
    with ModelSetDetector(model_set, max_l_loc=np.inf, object_workers=2) as shared:
        assert len(multiprocessing.active_children()) == 2  # one per object of the two
        for call in (lambda d, f: d.detect_frame(f, max_instances=16), lambda d, f: d.detect_frame(f, 1, 4)):
            one, two = [[call(d, f) for f in frames] for d in (here, shared)]
            assert all(list(b.detections) == list(a.detections) == [1, 4] for a, b in zip(one, two))
            assert all(set(b.timings) == set(a.timings) and b.seconds > 0 for a, b in zip(one, two))
            one, two = [d for r in one for d in r.all()], [d for r in two for d in r.all()]
            assert len(one) >= 4  # several verified poses over the four frames (6 with these tiny networks)
            for a, b in zip(one, two, strict=True):  # other thread counts round the sums: last digits only
                assert a.object_id == b.object_id and a.anchor_rank == b.anchor_rank
                assert np.allclose(a.T_cam_model, b.T_cam_model, atol=1e-6) and a.l_loc == pytest.approx(b.l_loc, rel=1e-3)
    assert multiprocessing.active_children() == []
    with pytest.raises(InputError, match="object_workers must be at least 1"):
        ModelSetDetector(model_set, object_workers=0)


def test_a_model_set_loads_only_the_objects_asked_for(model_set):
    assert list(ModelSetDetector(model_set, objects=[4]).detectors) == [4]
    with pytest.raises(InputError, match="no run of object"):
        ModelSetDetector(model_set, objects=[4, 7])
    with pytest.raises(InputError, match="needs a model set"):
        ModelSetDetector(model_set / "obj_000004", objects=[4])


def test_worker_processes_give_the_poses_of_one_process(tiny_synth, model_set, tmp_path):
    from pointvotenet.io.results import read_bop_csv

    def detect(workers: int) -> list:
        out = tmp_path / f"workers{workers}.csv"
        cmd = [sys.executable, "-m", "pointvotenet.cli", "detect", str(model_set), "--dataset", str(tiny_synth),
               "--split", "train", "--max-l-loc", "inf", "--max-instances", "16", "--workers", str(workers), "--out", str(out)]
        result = subprocess.run(cmd, capture_output=True, text=True)
        assert result.returncode == 0, result.stderr[-1500:]
        assert f"{workers} worker(s)" in result.stdout
        return read_bop_csv(out)

    one, two = detect(1), detect(2)
    assert len(one) >= 4  # several verified poses over the four frames (6 with these tiny networks)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in two] == [(r.scene_id, r.im_id, r.obj_id) for r in one]
    for a, b in zip(one, two):  # other thread counts round the network's sums otherwise: last digits only
        assert np.allclose(a.T_cam_model, b.T_cam_model, atol=1e-6) and a.score == pytest.approx(b.score, rel=1e-3)


def test_frame_workers_stop_when_left_refuse_no_workers_and_report_a_dead_one(tiny_synth, model_set, tmp_path):
    import multiprocessing

    from pointvotenet.detection.frame_workers import detect_frames
    from pointvotenet.errors import PointVoteNetError

    frames = list(BopDataset(tiny_synth).frames("train"))
    results = detect_frames(frames, 1, 2, dict(path=model_set))
    assert next(results).detections.keys() == {1, 4}
    assert len(multiprocessing.active_children()) == 2
    results.close()  # the caller stops early (or Ctrl-C): the workers are stopped, not waited for
    assert multiprocessing.active_children() == []
    with pytest.raises(InputError, match="workers must be at least 1"):
        detect_frames(frames, 1, 0, dict(path=tmp_path))
    # The parent checks the model set first; a worker that cannot load it stops its pool.
    with pytest.raises(PointVoteNetError, match="worker process stopped"):
        list(detect_frames(frames[:1], 1, 1, dict(path=tmp_path / "no_such_set")))


@pytest.mark.parametrize("value, expected", [("3", 3), ("4,2", 4), ("", None), ("0", None), ("many", None)])
def test_cpu_threads_follow_omp_num_threads(monkeypatch, value, expected):
    import os

    from pointvotenet.threads import cpu_threads

    monkeypatch.setenv("OMP_NUM_THREADS", value)
    assert cpu_threads() == (expected if expected is not None else os.cpu_count())


def test_workers_share_the_threads_a_user_allowed(monkeypatch):
    from pointvotenet.detection.frame_workers import threads_per_worker

    monkeypatch.setenv("OMP_NUM_THREADS", "6")
    assert [threads_per_worker(n) for n in (1, 2, 4, 8)] == [6, 3, 1, 1]


def test_broken_run_in_a_model_set_is_named_and_skipped_only_when_asked(tiny_synth, model_set, tmp_path):
    import shutil

    copy = tmp_path / "set"
    shutil.copytree(model_set, copy)
    (copy / "obj_000004" / "best.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="obj_000004.*--skip-broken"):
        ModelSetDetector(copy)
    with pytest.warns(UserWarning, match="skipped a broken run"):
        assert list(ModelSetDetector(copy, skip_broken=True).detectors) == [1]
    out = tmp_path / "r.csv"
    bad = subprocess.run([sys.executable, "-m", "pointvotenet.cli", "detect", str(copy), "--dataset", str(tiny_synth),
                          "--split", "train", "--out", str(out)], capture_output=True, text=True)
    assert bad.returncode == 1 and "obj_000004" in bad.stderr and "Traceback" not in bad.stderr
    assert not out.exists()


def test_detect_refuses_an_unwritable_output_before_the_work(tiny_synth, model_set, tmp_path):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    bad = subprocess.run([sys.executable, "-m", "pointvotenet.cli", "detect", str(model_set), "--dataset", str(tiny_synth),
                          "--split", "train", "--out", str(folder)], capture_output=True, text=True)
    assert bad.returncode == 1 and "is a folder" in bad.stderr and "detecting" not in bad.stderr


def test_a_damaged_example_cache_is_built_again(tiny_synth, tmp_path):
    ds = BopDataset(tiny_synth)
    config = _tiny_config(1)
    model = object_model(ds, 1, config)
    first = build_examples(ds, "train", model, config, True, 0, tmp_path, progress=False)
    everything = first.batch(np.arange(len(first)))
    (path,) = tmp_path.glob("examples_obj000001_*/shard_00000/features.npy")
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.warns(UserWarning, match="damaged example shard"):
        again = build_examples(ds, "train", model, config, True, 0, tmp_path, progress=False)
    assert np.array_equal(everything.features, again.batch(np.arange(len(again))).features)
    reread = build_examples(ds, "train", model, config, True, 0, tmp_path, progress=False)
    assert isinstance(reread.shards[0].features, np.memmap)  # read from the files, not held in memory
    assert np.array_equal(reread.batch(np.arange(len(reread))).labels, everything.labels)


def test_ranks_build_their_own_shards_and_read_the_others(tiny_synth, tmp_path, monkeypatch):
    import threading

    import pointvotenet.training.dataset_builder as builder

    monkeypatch.setattr(builder, "FRAMES_PER_SHARD", 2)
    ds = BopDataset(tiny_synth)
    config = _tiny_config(1)
    model = object_model(ds, 1, config)
    alone = build_examples(ds, "train", model, config, True, 0, None, progress=False)
    assert len(alone.shards) >= 2
    built: dict[int, object] = {}
    calls: dict[int, int] = {0: 0, 1: 0}
    instance_examples = builder.instance_examples

    def counted(*args, **kwargs):
        calls[int(threading.current_thread().name == "rank1")] += 1
        return instance_examples(*args, **kwargs)

    monkeypatch.setattr(builder, "instance_examples", counted)
    other = threading.Thread(name="rank1", target=lambda: built.setdefault(
        1, build_examples(ds, "train", model, config, True, 0, tmp_path, progress=False, rank=1, world=2)))
    other.start()
    built[0] = build_examples(ds, "train", model, config, True, 0, tmp_path, progress=False, rank=0, world=2)
    other.join(timeout=120)
    assert calls[0] > 0 and calls[1] > 0  # both ranks built: neither built everything
    everything = np.arange(len(alone))
    for rank in (0, 1):
        for name in ("features", "labels", "classes", "groups", "kinds"):
            assert np.array_equal(getattr(built[rank].batch(everything), name), getattr(alone.batch(everything), name))


def _claiming(obj_id: int, explained: float, cells: range):
    from pointvotenet.detection.depth_check import DepthCheck
    from pointvotenet.detection.detector import Detection

    check = DepthCheck(len(cells), len(cells), 0, 0, 0, explained * len(cells), explained, 2, claimed=np.array(cells))
    return Detection(obj_id, np.eye(4), 1e4, 0.9, 100, 1.0, 1.0, 1.0, 0.001, 0.1, 1e-4, 0, check)


def test_two_objects_claiming_the_same_pixels_keep_the_better_explained_one():
    from pointvotenet.detection.model_set import exclusive

    can, eggbox, duck = _claiming(5, 0.8, range(0, 100)), _claiming(10, 0.6, range(30, 130)), _claiming(9, 0.7, range(500, 600))
    kept = exclusive({5: [can], 10: [eggbox], 9: [duck]}, 0.3)
    assert kept == {5: [can], 10: [], 9: [duck]}  # the eggbox claims 70 % of the can's pixels; the duck stands apart
    assert exclusive({5: [can], 10: [eggbox]}, 0.8) == {5: [can], 10: [eggbox]}  # 70 % is within a looser bound
    worse_can = _claiming(5, 0.5, range(0, 100))
    assert exclusive({5: [worse_can], 10: [eggbox]}, 0.3) == {5: [], 10: [eggbox]}


def test_the_detect_benchmark_reports_a_model_set_on_any_bop_frame(tiny_synth, model_set, tmp_path):
    """Issue 34: the benchmark takes a model set and a dataset without training data of its own."""
    import json
    import shutil
    from pathlib import Path

    frame_only = tmp_path / "frame"  # one frame and the models, as a real frame comes
    shutil.copytree(tiny_synth / "models", frame_only / "models")
    shutil.copy(tiny_synth / "camera.json", frame_only / "camera.json")
    shutil.copytree(tiny_synth / "train", frame_only / "test")
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "detect_benchmark.py"
    proc = subprocess.run([sys.executable, str(script), str(model_set), str(frame_only), "--max-frames", "2",
                           "--json", str(tmp_path / "b.json")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "model set of 2 objects (1, 4), 2 frame(s)" in proc.stdout and "loading the set" in proc.stdout
    assert "floors (" in proc.stdout and "proposal" in proc.stdout  # each stage beside its floor
    report = json.loads((tmp_path / "b.json").read_text())["run"]
    assert sorted({r["object"] for r in report["rows"]}) == [1, 4] and len(report["rows"]) == 4
    assert report["seconds_per_frame"] > 0 and sum(r["target"] for r in report["rows"]) >= 2
