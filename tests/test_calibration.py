"""Calibrating a run's detection threshold on its held-out validation frames."""
import json
import re
import shutil
import subprocess
import sys
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from pointvotenet.config import loss_name, preset
from pointvotenet.errors import InputError
from pointvotenet.io.bop import BopDataset
from pointvotenet.io.results import read_bop_csv
from pointvotenet.layout import RunFolder, stored_calibration
from pointvotenet.training.calibration import calibrate, calibrate_run, choose_threshold, read_validation_frames


def test_threshold_keeps_the_most_right_minus_false_poses():
    # False poses only above the right ones: halfway (geometrically) to the first false, capped by the margin.
    assert choose_threshold([1.0, 2.0, 3.0], [10.0, 20.0], margin=2.0) == pytest.approx(np.sqrt(30.0))
    assert choose_threshold([1.0, 2.0, 3.0], [100.0], margin=2.0) == pytest.approx(6.0)
    # Interleaved: keeping 1..4 costs the false 2.5 but gains two right poses; 9 is not worth it.
    assert choose_threshold([1.0, 2.0, 3.0, 4.0], [0.5, 2.5, 9.0], margin=2.0) == pytest.approx(6.0)
    # Nothing to keep, or verification does not separate: no threshold.
    assert choose_threshold([], [1.0], margin=2.0) == np.inf
    assert choose_threshold([5.0], [1.0, 2.0], margin=2.0) == np.inf


class _FixedDetector:
    """Stands in for a Detector: returns a given pose (and l_loc) per frame id."""

    def __init__(self, model, poses):
        self.model, self.object_id, self.poses = model, 1, poses
        self.config = preset("fast")
        self.config.verification.max_l_loc = 1e-9  # calibration must lift it while it runs
        self.acceptor = "the run's"  # and set its acceptor aside

    def detect_frame(self, frame):
        assert self.config.verification.max_l_loc == np.inf and self.acceptor is None
        T, l_loc = self.poses[frame.im_id]
        found = [] if T is None else [SimpleNamespace(T_cam_model=T, l_loc=l_loc)]
        return SimpleNamespace(detections=found)


def test_calibrate_sorts_best_poses_into_right_wrong_and_false(tiny_bop):
    frames = list(BopDataset(tiny_bop).frames("test"))
    gt = [f.instances[0].T_cam_model for f in frames]
    off = gt[1].copy()
    off[:3, 3] += [0.05, 0.0, 0.0]  # 5 cm: wrong for a 12.3 cm box
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    model = SimpleNamespace(surface_points=points, diameter_m=0.123)
    detector = _FixedDetector(model, {0: (gt[0], 1e-4), 1: (off, 5e-4)})
    result = calibrate(detector, frames, [], symmetric=False, max_error_diameter=0.1, margin=3.0, progress=False)
    assert result.right == [1e-4] and result.wrong == [5e-4] and result.false == []
    # A wrong pose where the object is does not set the threshold: only the margin bounds it.
    assert result.max_l_loc == pytest.approx(3e-4)
    assert (result.kept_right, result.kept_wrong) == (1, 0)
    assert detector.config.verification.max_l_loc == 1e-9  # restored
    # Counted as a false pose, the wrong one bounds the threshold from above.
    strict = calibrate(detector, frames, [], False, 0.1, 3.0, progress=False, wrong_as_false=True)
    assert strict.max_l_loc == pytest.approx(np.sqrt(1e-4 * 5e-4)) and strict.kept_wrong == 0
    # Frame 0 said to be without the object: its pose is false and sets the threshold.
    detector.poses = {0: (gt[0], 5e-4), 1: (gt[1], 1e-4)}
    result = calibrate(detector, frames[1:], frames[:1], False, 0.1, 3.0, progress=False)
    assert result.right == [1e-4] and result.false == [5e-4] and result.kept_false == 0
    assert result.max_l_loc == pytest.approx(np.sqrt(1e-4 * 5e-4))
    # No right pose at all: no threshold; a frame without any pose is counted.
    detector.poses = {0: (gt[0], 1e-4), 1: (None, 0.0)}
    result = calibrate(detector, frames[1:], frames[:1], False, 0.1, 2.0, progress=False)
    assert result.right == [] and result.false == [1e-4] and result.no_pose_frames == 1
    assert result.max_l_loc == np.inf


def test_erase_object_removes_the_depth_where_the_object_is_seen_and_nothing_else(tiny_bop):
    from pointvotenet.io.cloud import depth_to_cloud
    from pointvotenet.training.calibration import erase_object

    frame = BopDataset(tiny_bop).frame("test", 0, 0)  # a plane at 0.8 m, the box posed at 0.75 m
    u, v = np.meshgrid(np.linspace(-0.02, 0.02, 21), np.linspace(-0.02, 0.02, 21))
    patch = np.column_stack([u.ravel(), v.ravel(), np.full(u.size, 0.05)])  # in the model's frame: on the plane
    depth = frame.depth_m()
    erased = erase_object(frame, 1, patch, 0.005)
    gone = (depth > 0) & (erased == 0)
    assert gone.sum() > 10 and np.array_equal(erased[~gone], depth[~gone])
    points = depth_to_cloud(depth, frame.camera.K).points
    cut = points[gone[depth > 0]]
    assert np.abs(cut[:, :2]).max() < 0.025  # only within 5 mm of the patch
    assert np.array_equal(erase_object(frame, 2, patch, 0.005), depth)  # no instance of object 2


class _ErasingDetector(_FixedDetector):
    """Also answers the erased frames, with a pose of its own loss."""

    use_rgb = False

    def __init__(self, model, poses, erased_l_loc):
        super().__init__(model, poses)
        self.erased_l_loc, self.depths = erased_l_loc, []

    def detect(self, cloud, K, image_size, max_instances, depth_m):
        self.depths.append(depth_m)
        return SimpleNamespace(detections=[SimpleNamespace(T_cam_model=np.eye(4), l_loc=self.erased_l_loc)])


def test_calibrate_counts_the_best_pose_on_an_erased_frame_as_false(tiny_bop):
    frames = list(BopDataset(tiny_bop).frames("test"))
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    model = SimpleNamespace(surface_points=points, diameter_m=0.123)
    poses = {f.im_id: (f.instances[0].T_cam_model, 1e-4) for f in frames}
    detector = _ErasingDetector(model, poses, 2e-4)
    result = calibrate(detector, frames, [], False, 0.1, 3.0, progress=False, erase_distance_m=0.02)
    assert result.right == [1e-4, 1e-4] and result.false == [2e-4, 2e-4] and result.absent_frames == 2
    assert result.max_l_loc == pytest.approx(np.sqrt(1e-4 * 2e-4))
    assert len(detector.depths) == 2 and all((d == 0).sum() > (frames[0].depth_m() == 0).sum() for d in detector.depths)
    plain = calibrate(detector, frames, [], False, 0.1, 3.0, progress=False)
    assert plain.false == [] and plain.max_l_loc == pytest.approx(3e-4)


def _evidence_pose(T, l_loc, share, free_space):
    return SimpleNamespace(T_cam_model=T, l_loc=l_loc, explained=0.95,
                           depth=SimpleNamespace(cells=400, violations=int(400 * free_space), explained=share))


class _EvidenceDetector(_ErasingDetector):
    """Right poses with the depth image's support on the frames, false ones without it where erased."""

    def __init__(self, model, frames):
        super().__init__(model, {}, 0.0)
        rng = np.random.default_rng(0)
        self.right = {f.im_id: f.instances[0].T_cam_model for f in frames}
        self.draw = lambda good: (10 ** rng.uniform(-5, -4), rng.uniform(0.5, 0.7), rng.uniform(0.0, 0.05)) if good \
            else (10 ** rng.uniform(-4, -3), rng.uniform(0.1, 0.3), rng.uniform(0.2, 0.4))

    def detect_frame(self, frame):
        assert self.acceptor is None
        return SimpleNamespace(detections=[_evidence_pose(self.right[frame.im_id], *self.draw(True))])

    def detect(self, cloud, K, image_size, max_instances, depth_m):
        return SimpleNamespace(detections=[_evidence_pose(np.eye(4), *self.draw(False))])


def test_calibrate_fits_an_acceptor_on_right_against_false_poses(tiny_bop):
    frames = list(BopDataset(tiny_bop).frames("test")) * 4  # 8 validation frames, and 8 erased
    model = SimpleNamespace(surface_points=np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3)), diameter_m=0.123)
    detector = _EvidenceDetector(model, frames)
    result = calibrate(detector, frames, [], False, 0.1, 3.0, progress=False, erase_distance_m=0.02, min_probability=0.5)
    assert len(result.right) == 8 and len(result.false) == 8
    assert result.acceptor is not None and result.accepted == (8, 0, 0)
    assert "the acceptor, which decides instead, accepts 8 of the 8 right poses and 0 of the 8 false ones" in result.summary()
    assert detector.acceptor == "the run's"  # restored
    assert calibrate(detector, frames, [], False, 0.1, 3.0, progress=False, erase_distance_m=0.02).acceptor is None
    few = calibrate(detector, frames[:4], [], False, 0.1, 3.0, progress=False, erase_distance_m=0.02, min_probability=0.5)
    assert few.acceptor is None and few.accepted == (0, 0, 0)  # 4 of each: too few to fit


def test_a_run_reads_its_acceptor_and_lets_it_decide(tiny_synth, tiny_run, tmp_path):
    from pointvotenet.detection.acceptance import Acceptor
    from pointvotenet.detection.detector import Detector
    from pointvotenet.detection.model_set import ModelSetDetector

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    with pytest.warns(UserWarning, match="fewer than 5 right or false poses .* no acceptor, the l_loc threshold decides"):
        calibrate_run(run, tiny_synth, progress=False, acceptor=True)
    report = json.loads((run / "calibration.json").read_text())
    assert report["acceptor"] is None and report["erase_object"] is True  # the acceptor's false poses: erased frames
    assert Detector(run).acceptor is None
    # Accepting nothing: its bias far below zero. The detector reports no pose, whatever the threshold.
    refuses = Acceptor([0.0] * 4, [1.0] * 4, [0.0] * 4, -50.0)
    (run / "calibration.json").write_text(json.dumps(report | {"acceptor": refuses.to_json()}))
    detector = Detector(run)
    assert detector.acceptor == refuses
    detector.config.proposal.min_probability = 0.0  # a 2-epoch model: do not stop at the proposal
    frame = BopDataset(tiny_synth).frame("train", 0, 0)
    assert detector.detect_frame(frame).detections == []
    # An l_loc threshold asked for decides instead; a preset's inference settings drop the acceptor too.
    assert ModelSetDetector(run, max_l_loc=1.0).detectors[1].acceptor is None
    assert Detector(run, "cpu").acceptor is None
    (run / "calibration.json").write_text(json.dumps(report | {"acceptor": refuses.to_json() | {"weights": [1.0]}}))
    with pytest.raises(InputError, match="holds an acceptor this version cannot read"):
        Detector(run)


def test_calibration_over_worker_processes_sees_the_poses_of_one_process(tiny_synth, tiny_run, tmp_path):
    runs = []
    for workers in (1, 2):
        run = tmp_path / f"run{workers}"
        shutil.copytree(tiny_run, run)
        runs.append(calibrate_run(run, tiny_synth, progress=False, acceptor=False, erase_object=True, workers=workers))
    one, two = runs
    # The validation frame and its erased copy: one best pose each at least (the tiny run finds some).
    assert len(one.right) + len(one.wrong) + len(one.false) >= 1
    assert (len(two.right), len(two.wrong), len(two.false), two.no_pose_frames) == \
        (len(one.right), len(one.wrong), len(one.false), one.no_pose_frames)
    # Other thread counts round the network's sums: the losses agree but in their last digits.
    assert np.allclose(two.right + two.wrong + two.false, one.right + one.wrong + one.false, rtol=1e-3)
    assert two.max_l_loc == pytest.approx(one.max_l_loc, rel=1e-3)


def test_calibrate_run_stores_the_threshold_in_the_run(tiny_synth, tiny_run, tmp_path):
    from pointvotenet.config import load_config
    from pointvotenet.detection.detector import Detector
    from pointvotenet.model.checkpoint import load_checkpoint

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    split, ids = read_validation_frames(run)
    assert split == "train" and len(ids) == 1  # 10 % of 4 frames, at least one
    before = {name: (run / name).read_bytes() for name in ("best.pt", "config.yaml")}
    result = calibrate_run(run, tiny_synth, progress=False, acceptor=False)
    assert result.present_frames == 1 and result.absent_frames == 0
    assert len(result.right) + len(result.wrong) + result.no_pose_frames == 1
    # The threshold is an artefact of the run: calibration.json alone; checkpoint and config stay.
    assert {name: (run / name).read_bytes() for name in before} == before
    assert load_checkpoint(run / "best.pt").config.verification.max_l_loc == np.inf
    assert load_config(run / "config.yaml").verification.max_l_loc == np.inf
    report = json.loads((run / "calibration.json").read_text())
    assert report["present_frames"] == 1 and report["checkpoint_epoch"] == 2 and report["wrong_as_false"] is False
    from typer.testing import CliRunner

    from pointvotenet.cli import app

    result = CliRunner().invoke(app, ["calibrate", str(run), str(tiny_synth), "--count-wrong", "--no-acceptor"])
    assert result.exit_code == 0, result.output
    assert json.loads((run / "calibration.json").read_text())["wrong_as_false"] is True
    result = CliRunner().invoke(app, ["calibrate", str(run), str(tiny_synth), "--erase-object", "--no-acceptor"])
    assert result.exit_code == 0, result.output
    erased = json.loads((run / "calibration.json").read_text())
    assert erased["erase_object"] is True and erased["absent_frames"] == 1  # the validation frame, erased
    assert len(erased["right"]) + len(erased["wrong"]) + len(erased["false"]) + erased["no_pose_frames"] == 2
    # The detector applies it; a preset's inference settings do not; a stale one warns and is unused.
    report["max_l_loc"] = 1.5e-4
    (run / "calibration.json").write_text(json.dumps(report))
    assert Detector(run).config.verification.max_l_loc == 1.5e-4
    assert Detector(run, "cpu").config.verification.max_l_loc == np.inf
    (run / "calibration.json").write_text(json.dumps(report | {"checkpoint_epoch": 7}))
    with pytest.warns(UserWarning, match="calibrated for the checkpoint of epoch 7"):
        assert Detector(run).config.verification.max_l_loc == np.inf
    # A report names the loss it was calibrated for; one written before the depth comparison was the plain l_loc's.
    loss = report["loss"]
    assert loss == loss_name(Detector(run).config.verification) == "l_loc/explained^2, edges^1"  # the cpu preset's
    (run / "calibration.json").write_text(json.dumps(report | {"loss": "l_loc/explained^1"}))
    with pytest.warns(UserWarning, match=re.escape(f"calibrated for the loss l_loc/explained^1, not the {loss}")):
        assert Detector(run).config.verification.max_l_loc == np.inf
    legacy = {k: v for k, v in report.items() if k != "loss"} | {"max_l_loc": 2.5e-4}
    (run / "calibration.json").write_text(json.dumps(legacy))  # written before the depth comparison
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        threshold = Detector(run).config.verification.max_l_loc
    assert threshold == np.inf and any("calibrated for the loss l_loc," in str(w.message) for w in caught)
    plain = Detector(run)
    plain.config.verification.depth_exponent = 0.0  # what the legacy report was calibrated for
    assert stored_calibration(RunFolder(run), plain.checkpoint.epoch, loss_name(plain.config.verification))[0] == 2.5e-4
    assert Detector(run, "paper").config.verification.max_l_loc == np.inf  # a preset's settings drop it
    (run / "calibration.json").write_text("{not json")
    with pytest.raises(InputError, match="calibration.json"):
        Detector(run)
    with pytest.raises(InputError, match="expected a run folder"):
        calibrate_run(run / "best.pt", tiny_synth, progress=False)
    (run / "validation_frames.json").unlink()
    with pytest.raises(InputError, match="validation frames"):
        calibrate_run(run, tiny_synth, progress=False)


def test_detector_reports_only_poses_under_its_threshold(tiny_synth, tiny_run, monkeypatch):
    from pointvotenet.detection.detector import Detector

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # ICP on one thread: the two runs' l_loc equal to the bit
    detector = Detector(tiny_run)
    detector.config.proposal.min_probability = 0.0  # a 2-epoch model: do not stop at the proposal
    frame = BopDataset(tiny_synth).frame("train", 0, 0)
    losses = [d.l_loc for d in detector.detect_frame(frame, max_instances=16).detections]
    assert losses and detector.config.verification.max_l_loc == np.inf
    detector.config.verification.max_l_loc = float(np.median(losses))
    kept = [d.l_loc for d in detector.detect_frame(frame, max_instances=16).detections]
    assert kept == [x for x in losses if x <= np.median(losses)]


def test_cli_detect_threshold_option(tiny_synth, tiny_run, tmp_path):
    def run(*extra):
        out = tmp_path / "results.csv"
        proc = subprocess.run([sys.executable, "-m", "pointvotenet.cli", "detect", str(tiny_run), "--dataset", str(tiny_synth),
                               "--split", "train", "--frames", "0", "--scenes", "0", "--out", str(out), "--preset", "fast",
                               *extra], capture_output=True, text=True)
        return proc, out

    proc, out = run("--max-l-loc", "1e-30")
    assert proc.returncode == 0, proc.stderr
    assert read_bop_csv(out) == []  # no pose is that good
    proc, _ = run("--max-l-loc", "-1")
    assert proc.returncode == 1 and "--max-l-loc must be positive" in proc.stderr and "Traceback" not in proc.stderr


def test_a_threshold_calibrated_before_the_verification_additions_warns(tiny_run, tmp_path):
    import warnings

    import torch

    from pointvotenet.model.checkpoint import load_checkpoint

    data = torch.load(tiny_run / "best.pt", weights_only=True)
    data["config"]["verification"]["max_l_loc"] = 1e-3
    current = tmp_path / "current.pt"
    torch.save(data, current)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_checkpoint(current).config.verification.explained_exponent == 2.0  # cpu preset
    del data["config"]["verification"]["support_plane"]  # as the version before the support plane wrote it
    older = tmp_path / "older.pt"
    torch.save(data, older)
    with pytest.warns(UserWarning, match=r"\(support_plane\); run 'pointvotenet calibrate'"):
        load_checkpoint(older)
    for key in ("explained_exponent", "explained_distance_m", "missing_depth_hides"):
        del data["config"]["verification"][key]  # as an older version still wrote it
    torch.save(data, older)
    with pytest.warns(UserWarning, match="explained_exponent, missing_depth_hides, support_plane"):
        load_checkpoint(older)
    for key in ("color_gain_min", "color_gain_max"):
        del data["config"]["verification"][key]  # as the version before the colour gain wrote it
    torch.save(data, older)
    with pytest.warns(UserWarning, match="support_plane, color_gain_min, color_gain_max"):
        load_checkpoint(older)
    del data["config"]["voting"]["normals_per_keypoint"]  # as the version before the face normals wrote it
    torch.save(data, older)
    with pytest.warns(UserWarning, match="color_gain_max, normals_per_keypoint"):
        assert load_checkpoint(older).config.voting.normals_per_keypoint == 2  # cpu preset


def test_a_run_trained_before_the_learning_rate_decay_loads_without_it(tiny_run, tmp_path):
    import torch

    from pointvotenet.model.checkpoint import load_checkpoint

    data = torch.load(tiny_run / "best.pt", weights_only=True)
    data["config"]["training"]["decay_epochs"] = 1
    current = tmp_path / "current.pt"
    torch.save(data, current)
    assert load_checkpoint(current).config.training.decay_epochs == 1
    del data["config"]["training"]["decay_epochs"]  # as an older version wrote it: one learning rate
    older = tmp_path / "older.pt"
    torch.save(data, older)
    assert load_checkpoint(older).config.training.decay_epochs == 0


def test_a_run_calibrated_before_the_silhouette_edges_loads_without_them(tiny_run, tmp_path):
    import torch

    from pointvotenet.model.checkpoint import load_checkpoint

    data = torch.load(tiny_run / "best.pt", weights_only=True)
    assert load_checkpoint(tiny_run / "best.pt").config.verification.boundary_exponent == 1.0  # the cpu preset's
    del data["config"]["verification"]["boundary_exponent"]  # as an older version wrote it
    older = tmp_path / "older.pt"
    torch.save(data, older)
    config = load_checkpoint(older).config
    assert config.verification.boundary_exponent == 0.0 and loss_name(config.verification) == "l_loc/explained^2"
