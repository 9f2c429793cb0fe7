import numpy as np
import pytest

from pointvotenet.errors import InputError
from pointvotenet.evaluation.metrics import add_error, adds_error, pose_error
from pointvotenet.geometry.transforms import axis_angle_to_matrix, make_transform
from pointvotenet.io.results import PoseRow, read_bop_csv, write_bop_csv


def test_bop_csv_round_trip(tmp_path):
    T = make_transform(axis_angle_to_matrix([0, 1, 0], 0.3), [0.1, -0.02, 0.9])
    write_bop_csv(tmp_path / "r.csv", [PoseRow(2, 17, 6, 0.75, T, 1.25)])
    text = (tmp_path / "r.csv").read_text().splitlines()
    assert text[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert "100.0000 -20.0000 900.0000" in text[1]  # t in millimetres
    (row,) = read_bop_csv(tmp_path / "r.csv")
    assert (row.scene_id, row.im_id, row.obj_id) == (2, 17, 6) and row.time_s == pytest.approx(1.25)
    assert np.allclose(row.T_cam_model, T, atol=1e-7)
    (tmp_path / "bad.csv").write_text("a,b\n")
    with pytest.raises(InputError, match="expected the BOP CSV header"):
        read_bop_csv(tmp_path / "bad.csv")


def test_add_and_adds_on_hand_computed_cases():
    points = np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.05, 0], [0, -0.05, 0]])
    T = np.eye(4)
    shifted = make_transform(np.eye(3), [0.003, 0.004, 0])
    assert add_error(shifted, T, points) == pytest.approx(0.005)
    # 180 degrees about z maps this point set onto itself: ADD-S is 0, ADD is large.
    flipped = make_transform(axis_angle_to_matrix([0, 0, 1], np.pi), np.zeros(3))
    assert adds_error(flipped, T, points) == pytest.approx(0.0, abs=1e-12)
    assert add_error(flipped, T, points) == pytest.approx((0.2 + 0.2 + 0.1 + 0.1) / 4)
    assert pose_error(flipped, T, points, symmetric=True) == (pytest.approx(0.0, abs=1e-12), "adds")
