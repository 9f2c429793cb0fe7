"""Outputs are checked before the work: a bad output path fails at once, in one line, with nothing written."""
import subprocess
import sys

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
