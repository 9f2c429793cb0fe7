"""BOP's average recall: VSD on constructed depth images, the per-threshold matching, and
AR_VSD / AR_MSSD / AR_MSPD / AR pinned on the tiny dataset."""
import json
import subprocess
import sys

import numpy as np
import pytest

from pointvotenet.evaluation.bop_recall import evaluate_bop, match_count, symmetry_step_deg
from pointvotenet.evaluation.metrics import distance_image, vsd_errors
from pointvotenet.geometry.transforms import axis_angle_to_matrix, make_transform
from pointvotenet.io.bop import BopDataset
from pointvotenet.io.results import PoseRow, write_bop_csv

# A focal length so long that distance equals depth to 1e-12: the cases below stay hand-computable.
K_FLAT = np.array([[1e9, 0.0, 1.0], [0.0, 1e9, 0.5], [0.0, 0.0, 1.0]])


def test_distance_image_is_the_length_of_the_ray():
    K = np.array([[100.0, 0.0, 1.0], [0.0, 100.0, 0.0], [0.0, 0.0, 1.0]])
    depth = np.full((1, 3), 2.0)
    expected = 2.0 * np.sqrt(((np.arange(3) - 1.0) / 100.0) ** 2 + 1.0)
    np.testing.assert_allclose(distance_image(depth, K)[0], expected)


def test_vsd_on_hand_computed_depth_images():
    test = np.array([[0.0, 1.0, 1.0], [1.0, 1.0, 0.5]])  # no depth at (0, 0); an occluder at (1, 2)
    gt = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    est = np.array([[0.0, 1.0, 1.02], [0.0, 0.0, 1.0]])
    # Visible in the true pose: (0, 0) (no depth there), (0, 1), (0, 2). In the estimate: (0, 1);
    # (0, 2) lies 2 cm behind the surface but is visible in the true pose; (1, 2) is hidden.
    # Union 3, intersection 2, misalignments 0 and 0.02 m = 0.2 x the diameter.
    errors = vsd_errors(test, est, gt, K_FLAT, delta=0.015, taus=np.array([0.1, 0.3]), diameter=0.1)
    np.testing.assert_allclose(errors, [2 / 3, 1 / 3])
    assert vsd_errors(test, gt, gt, K_FLAT, 0.015, np.array([0.1]), 0.1) == pytest.approx([0.0])
    nothing = np.zeros_like(gt)
    assert vsd_errors(test, nothing, nothing, K_FLAT, 0.015, np.array([0.1, 0.2]), 0.1).tolist() == [1.0, 1.0]


def test_matching_per_threshold_takes_the_lowest_error_below_it():
    # Rows are estimates in descending score order, columns targets.
    assert match_count(np.array([[0.02, 0.01], [0.03, 0.5]]), 0.04) == 2  # the first takes target 1
    assert match_count(np.array([[0.01, 0.02], [0.5, 0.03]]), 0.025) == 1  # the second finds none below
    assert match_count(np.array([[0.01, 0.02], [0.5, 0.03]]), 0.04) == 2
    assert match_count(np.array([[0.01], [0.0]]), 0.05) == 1  # one target is matched once
    assert match_count(np.zeros((0, 2)), 0.05) == 0


def test_symmetry_step_is_bops():
    # bop_toolkit: ceil(pi / 0.01) = 315 steps per turn.
    assert 360.0 / symmetry_step_deg() == pytest.approx(315)


def test_average_recall_pinned_on_the_tiny_dataset(tiny_bop):
    ds = BopDataset(tiny_bop)
    gt = {f.im_id: f.instances[0].T_cam_model for f in ds.frames("test")}
    flip = make_transform(axis_angle_to_matrix([0, 0, 1], np.pi), np.zeros(3))  # the box's declared symmetry
    right = PoseRow(0, 0, 1, 0.9, gt[0] @ flip, 1.0)
    # Frame 0 right under the symmetry, frame 1 without an estimate: half of every recall.
    half = evaluate_bop(ds, [right])
    assert (half.overall.vsd, half.overall.mssd, half.overall.mspd, half.overall.ar) == (0.5, 0.5, 0.5, 0.5)
    assert half.overall.targets == 2 and half.objects[1].ar == 0.5
    # Frame 1 shifted 2 cm sideways. MSSD 0.02 m: below 0.2-0.5 x the 0.1229 m diameter (7 of
    # 10). MSPD 100 px x 0.02 m / 0.73 m (the nearest vertices) = 2.74 px: below 3-5 px of the
    # thresholds 0.5-5 px at this 64 px wide image (5 of 10).
    shifted = PoseRow(0, 1, 1, 0.8, make_transform(np.eye(3), [0.02, 0, 0]) @ gt[1], 1.0)
    both = evaluate_bop(ds, [right, shifted])
    assert both.overall.mssd == pytest.approx((10 + 7) / 20)
    assert both.overall.mspd == pytest.approx((10 + 5) / 20)
    # VSD: the shifted box overlaps the true one by 3/5 of its 10 cm width: some of the 100
    # (tau, theta) pairs accept it, not all.
    assert 0.5 < both.overall.vsd < 1.0
    assert both.overall.ar == pytest.approx(np.mean([both.overall.vsd, both.overall.mssd, both.overall.mspd]))
    # Only the n best-scored estimates count (n = the object's instances in the frame): a wrong
    # pose scored above the right one in frame 0 takes its place.
    wrong = PoseRow(0, 0, 1, 0.95, make_transform(np.eye(3), [0.3, 0, 0]) @ gt[0], 1.0)
    assert evaluate_bop(ds, [right, wrong]).overall.ar == 0.0
    assert evaluate_bop(ds, [right, PoseRow(0, 0, 1, 0.5, wrong.T_cam_model, 1.0)]).overall.ar == 0.5


def test_cli_evaluate_bop_prints_the_average_recalls(tiny_bop, tmp_path):
    ds = BopDataset(tiny_bop)
    write_bop_csv(tmp_path / "r.csv", [PoseRow(0, 0, 1, 1.0, ds.frame("test", 0, 0).instances[0].T_cam_model, 0.5)])
    result = subprocess.run([sys.executable, "-m", "pointvotenet.cli", "evaluate", str(tiny_bop), str(tmp_path / "r.csv"),
                             "--bop", "--json", str(tmp_path / "e.json")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-1500:]
    for name in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR"):
        assert name in result.stdout
    bop = json.loads((tmp_path / "e.json").read_text())["bop"]
    assert (bop["ar"], bop["ar_vsd"], bop["ar_mssd"], bop["ar_mspd"], bop["targets"]) == (0.5, 0.5, 0.5, 0.5, 2)
    assert bop["objects"]["1"]["ar"] == 0.5
