"""Outputs are checked before the work: a bad output path fails at once, in one line, with nothing written."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pointvotenet.atomic import check_output_dir, check_output_file
from pointvotenet.errors import InputError


def test_output_checks(tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(InputError, match="is a folder"):
        check_output_file(folder)
    with pytest.raises(InputError, match="is a file, not a folder"):
        check_output_file(a_file / "out.csv")
    with pytest.raises(InputError, match="is a file; expected a folder"):
        check_output_dir(a_file)
    check_output_file(tmp_path / "new" / "deeper" / "out.csv")  # folders that can be created pass
    check_output_dir(tmp_path / "new_folder")
    assert not (tmp_path / "new").exists()


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pointvotenet.cli", *map(str, args)], capture_output=True, text=True)


def test_commands_refuse_a_file_where_their_output_folder_goes(tiny_synth, tmp_path):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    for args in (["synth", a_file, "--scenes", "1", "--frames-per-scene", "1"],
                 ["train", tiny_synth, "--object", "1", "--out", a_file],
                 ["train", tiny_synth, "--object", "1", "--out", tmp_path / "run", "--cache-dir", a_file],
                 ["evaluate", tiny_synth, tmp_path / "none.csv", "--json", tmp_path],
                 ["render", tmp_path / "none.csv", tiny_synth, a_file]):
        result = _cli(*args)
        assert result.returncode == 1, (args, result.stderr[-500:])
        assert "Traceback" not in result.stderr and result.stderr.count("\n") == 1, (args, result.stderr)
        assert str(a_file) in result.stderr or str(tmp_path) in result.stderr
    assert a_file.read_text() == "x" and not (tmp_path / "run").exists()


def test_out_of_range_config_values_are_refused_at_load(tiny_synth, tmp_path):
    from pointvotenet.config import preset, save_config

    config = preset("fast")
    config.training.batch_size = 0
    save_config(config, tmp_path / "bad.yaml")
    result = _cli("train", tiny_synth, "--object", "1", "--out", tmp_path / "run", "--config", tmp_path / "bad.yaml")
    assert result.returncode == 1 and "training.batch_size must be at least 1, got 0" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "run").exists()


def test_more_targets_than_objects_and_cuda_without_a_gpu_are_one_line_errors(tiny_synth, tiny_run, tmp_path):
    import torch

    result = _cli("synth", tmp_path / "ds", "--targets", "20", "--scenes", "1", "--frames-per-scene", "1")
    assert result.returncode == 1 and "asks for 20 targets per scene but there are only 8 objects" in result.stderr
    if not torch.cuda.is_available():
        result = _cli("detect", tiny_run, "--dataset", tiny_synth, "--split", "train", "--device", "cuda", "--out", tmp_path / "r.csv")
        assert result.returncode == 1 and "no CUDA device is available" in result.stderr and "Traceback" not in result.stderr


def test_an_unexpected_failure_is_one_line_with_the_hint_to_debug(monkeypatch, capsys):
    from pointvotenet import cli
    from pointvotenet.cli import entry

    def broken(**_):
        raise RuntimeError("something no check foresaw")

    monkeypatch.setattr(entry, "app", broken)
    monkeypatch.setattr(sys, "argv", ["pointvotenet", "info", "x"])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unexpected RuntimeError: something no check foresaw" in err and "--debug" in err
    monkeypatch.setattr(sys, "argv", ["pointvotenet", "--debug", "info", "x"])
    with pytest.raises(RuntimeError):
        cli.main()


def test_written_files_follow_the_umask(tmp_path):
    import os

    from pointvotenet import atomic

    old = os.umask(0o022)
    try:
        atomic.write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert (os.stat(tmp_path / "a.txt").st_mode & 0o777) == 0o644


def test_results_survive_a_write_that_fails_at_the_end(tiny_synth, tiny_run, tmp_path, monkeypatch, capsys):
    """The output passed its check before the work, then the write fails (a full disk, say):
    the results land in the temporary folder and the one-line error says where."""
    from pointvotenet import atomic, cli
    from pointvotenet.io.results import read_bop_csv

    out = tmp_path / "poses.csv"
    real_replace = atomic.os.replace

    def disk_full(src, dst):
        if Path(dst) == out:
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", disk_full)
    monkeypatch.setattr(sys, "argv", ["pointvotenet", "detect", str(tiny_run), "--dataset", str(tiny_synth),
                                      "--split", "train", "--preset", "fast", "--max-l-loc", "inf", "--out", str(out)])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert exit_info.value.code == 1 and "No space left on device" in err and str(out) in err
    rescued = Path(err.split("saved to ")[1].split(" instead")[0])
    assert rescued.name == "poses.csv" and not out.exists()
    assert len(read_bop_csv(rescued)) >= 1  # every frame's poses are there
    shutil.rmtree(rescued.parent)
