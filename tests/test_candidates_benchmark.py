"""The candidates benchmark's bookkeeping: oracle, choice and rank per target."""
import importlib.util
from pathlib import Path

spec = importlib.util.spec_from_file_location(
    "candidates_benchmark", Path(__file__).resolve().parents[1] / "benchmarks" / "candidates_benchmark.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def _row(frame, rank, l_loc, error_d):
    return {"frame": frame, "object": 1, "rank": rank, "l_loc": l_loc, "error_d": error_d}


def test_a_right_candidate_counts_for_the_oracle_and_is_chosen_only_when_ranked_first():
    rows = [_row(0, 0, 1.0, 0.5), _row(0, 1, 2.0, 0.05), _row(0, 20, 0.5, 0.01)]
    targets = [{"frame": 0, "object": 1}, {"frame": 1, "object": 1}]  # the second frame gave no candidate
    first16 = bench.summarise(rows, targets, 16, "l_loc")[1]
    assert first16 == {"targets": 2, "oracle": 1, "chosen": 0, "ranks": [2]}  # the right one ranked second
    first32 = bench.summarise(rows, targets, 32, "l_loc")[1]
    assert first32 == {"targets": 2, "oracle": 1, "chosen": 1, "ranks": [1]}  # anchor 20's pose is lowest and right
