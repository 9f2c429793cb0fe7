"""The sensor comparison's statistics, on depth images whose answer is known."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

spec = importlib.util.spec_from_file_location(
    "sensor_comparison", Path(__file__).resolve().parents[1] / "benchmarks" / "sensor_comparison.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def _step_scene() -> np.ndarray:
    """A plane at 1.0 m, its right half a box face at 0.8 m, with a 5-pixel shadow band and one lost pixel."""
    depth = np.full((40, 60), 1.0)
    depth[:, 30:] = 0.8
    depth[:, 25:30] = 0.0  # shadow band between the two surfaces
    depth[5, 5] = 0.0  # a single lost pixel
    return depth


def test_holes_and_shadow_bands_are_told_apart():
    holes = bench.hole_statistics(_step_scene())
    assert holes["missing"] == pytest.approx((40 * 5 + 1) / (40 * 60))
    assert holes["regions per 10k px"] == pytest.approx(2 * 1e4 / (40 * 60))
    assert holes["missing in small regions"] == pytest.approx(1 / 201)
    shadows = bench.shadow_statistics(_step_scene())
    assert shadows["shadow bands"] == 40 and shadows["median band px"] == 5  # the single pixel lies on one surface


def test_an_edge_smeared_over_pixels_counts_them_as_flying():
    depth = np.full((10, 20), 1.0)
    depth[:, 10:] = 0.8
    sharp = bench.edge_statistics(depth)
    assert sharp == {"jumps": 10.0, "flying px per jump": 0.0}
    depth[:, 10], depth[:, 11] = 0.93, 0.87  # two pixels between the surfaces
    depth[:, 12:] = 0.8
    assert bench.edge_statistics(depth)["flying px per jump"] == pytest.approx(2.0)


def test_roughness_reads_white_noise_as_its_sigma_and_quantised_plateaus_as_equal_neighbours():
    rng = np.random.default_rng(0)
    depth = 1.0 + 0.002 * rng.standard_normal((200, 200))
    stats = bench.noise_statistics(depth)
    assert stats["roughness mm 0.8-1.2 m"] == pytest.approx(2.0, rel=0.05)
    assert np.isnan(stats["roughness mm 0.4-0.8 m"])  # no pixel there
    assert stats["equal neighbours"] < 0.01
    assert bench.noise_statistics(np.round(depth, 2))["equal neighbours"] > 0.5  # 1 cm steps: mostly plateaus
