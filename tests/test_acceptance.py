"""The calibrated acceptor: fitted on right against false poses, read back, applied."""
from types import SimpleNamespace

import numpy as np
import pytest

from pointvotenet.detection.acceptance import FEATURES, MIN_EACH, Acceptor, evidence, fit


def _pose(l_loc: float, share: float, free_space: float, foreground: float, cells: int = 400):
    depth = SimpleNamespace(cells=cells, violations=int(round(free_space * cells)), explained=share)
    return SimpleNamespace(l_loc=l_loc, explained=foreground, depth=depth)


def _poses(rng, n: int, right: bool) -> list:
    if right:  # low loss, most of the silhouette explained, little free space
        return [_pose(10 ** rng.uniform(-5.5, -4), rng.uniform(0.45, 0.8), rng.uniform(0.0, 0.1), rng.uniform(0.9, 1.0))
                for _ in range(n)]
    return [_pose(10 ** rng.uniform(-4.5, -2), rng.uniform(0.1, 0.4), rng.uniform(0.15, 0.5), rng.uniform(0.5, 0.95))
            for _ in range(n)]


def test_evidence_reads_the_four_numbers_of_a_pose():
    x = evidence(_pose(1e-4, 0.6, 0.05, 0.9))
    assert len(x) == len(FEATURES)
    np.testing.assert_allclose(x, [np.log(1e-4), 0.6, 0.05, 0.9])
    assert evidence(_pose(np.inf, 0.6, 0.05, 0.9))[0] == 0.0  # an infinite loss is capped, not NaN
    assert np.all(np.isnan(evidence(SimpleNamespace(l_loc=1e-4, explained=0.9, depth=None))))


def test_fit_tells_right_poses_from_false_ones_it_did_not_see():
    rng = np.random.default_rng(0)
    acceptor = fit(_poses(rng, 18, True), _poses(rng, 24, False))
    assert acceptor is not None and acceptor.min_probability == 0.5
    right, false = _poses(rng, 200, True), _poses(rng, 200, False)
    assert np.mean([acceptor.accepts(d) for d in right]) > 0.9
    assert np.mean([acceptor.accepts(d) for d in false]) < 0.1
    # Free space counts against a pose: the same pose seeing through more of its silhouette is less likely right.
    assert acceptor.probability(_pose(1e-5, 0.6, 0.02, 0.95)) > acceptor.probability(_pose(1e-5, 0.6, 0.4, 0.95))
    # Without a depth comparison there is no evidence: never accepted.
    assert acceptor.probability(SimpleNamespace(l_loc=1e-6, explained=1.0, depth=None)) == 0.0


def test_fit_needs_enough_poses_of_each_kind():
    rng = np.random.default_rng(1)
    assert fit(_poses(rng, 20, True), _poses(rng, MIN_EACH - 1, False)) is None
    assert fit(_poses(rng, MIN_EACH - 1, True), _poses(rng, 20, False)) is None


def test_an_acceptor_survives_its_json_and_refuses_another_versions():
    rng = np.random.default_rng(2)
    acceptor = fit(_poses(rng, 10, True), _poses(rng, 10, False), min_probability=0.3)
    back = Acceptor.from_json(acceptor.to_json())
    pose = _pose(3e-5, 0.5, 0.1, 0.9)
    assert back.probability(pose) == pytest.approx(acceptor.probability(pose)) and back.min_probability == 0.3
    with pytest.raises(ValueError, match="reads"):
        Acceptor.from_json(acceptor.to_json() | {"features": ["l_loc"]})
    with pytest.raises(ValueError, match="needs 4"):
        Acceptor.from_json(acceptor.to_json() | {"weights": [1.0]})


def test_the_probability_to_pass_is_a_probability():
    from pointvotenet.config import from_dict
    from pointvotenet.errors import ConfigError

    assert from_dict({"calibration": {"min_probability": 0.3}}).calibration.min_probability == 0.3
    with pytest.raises(ConfigError, match=r"calibration.min_probability must lie in \[0, 1\], got 1.5"):
        from_dict({"calibration": {"min_probability": 1.5}}, "mine.yaml")


def test_the_detector_asks_the_acceptor_of_the_pose_it_chose_not_of_every_candidate():
    from pointvotenet.config import preset
    from pointvotenet.detection.detector import Detector

    best, worse = _pose(1e-5, 0.6, 0.05, 0.95), _pose(1e-2, 0.1, 0.05, 0.95)
    for d, x in ((best, 0.0), (worse, 0.5)):
        d.T_cam_model = np.eye(4)
        d.T_cam_model[0, 3] = x
    detector = Detector.__new__(Detector)
    detector.config, detector.model = preset("fast"), SimpleNamespace(diagonal_m=0.1)
    detector.candidates = lambda *args, **kwargs: ([worse, best], {})
    detector.acceptor = SimpleNamespace(accepts=lambda d: d is worse)  # the chosen pose is refused
    assert detector.detect(np.zeros((10, 3))).detections == []
    detector.acceptor = SimpleNamespace(accepts=lambda d: d is best)
    assert detector.detect(np.zeros((10, 3))).detections == [best]
    detector.acceptor = SimpleNamespace(accepts=lambda d: True)  # two instances apart: both asked, both kept
    assert detector.detect(np.zeros((10, 3)), max_instances=2).detections == [best, worse]
