"""The ``stereo-rcnn`` dispatcher and the ``synth`` subcommand, run as a user runs them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from tests.support import REPO



def _cli(*args: str, hide_torch: bool = False) -> subprocess.CompletedProcess:
    # torch hidden: importing it raises ImportError, as in an install without it
    prelude = "import sys; sys.modules['torch'] = None; " if hide_torch else "import sys; "
    code = (prelude + "from stereo_rcnn.cli import main; rc = main(sys.argv[1:]); "
            "assert 'torch' not in sys.modules or sys.modules['torch'] is None, 'torch imported'; sys.exit(rc)")
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


def _one_line_error(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    return lines[0]


def test_help_lists_the_subcommands() -> None:
    res = subprocess.run([sys.executable, "-m", "stereo_rcnn", "--help"], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    for name in ("synth", "train", "predict", "evaluate", "oracle", "export", "serve", "detect"):
        assert name in res.stdout


@pytest.mark.parametrize("command", ["serve", "detect", "evaluate", "oracle", "synth"])
def test_torch_free_commands_parse_without_torch(command: str) -> None:
    res = _cli(command, "--help", hide_torch=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f"usage: stereo-rcnn {command}")


def test_synth_help() -> None:
    res = _cli("synth", "--help", hide_torch=True)
    assert res.returncode == 0, res.stderr
    assert "--count" in res.stdout and "--val-fraction" in res.stdout


def test_unknown_subcommand_exits_2_with_one_line() -> None:
    line = _one_line_error(_cli("frobnicate"))
    assert "frobnicate" in line


def test_bad_arguments_exit_2_with_one_line(tmp_path: Path) -> None:
    assert "--count" in _one_line_error(_cli("synth", "--out", str(tmp_path / "d")))
    assert "--count" in _one_line_error(_cli("synth", "--out", str(tmp_path / "d"), "--count", "many"))
    assert "--bogus" in _one_line_error(_cli("synth", "--out", str(tmp_path / "d"), "--count", "1", "--bogus"))


@pytest.mark.parametrize("args, word", [
    (("--count", "0"), "--count"),
    (("--count", "-3"), "--count"),
    (("--count", "1", "--val-fraction", "2"), "--val-fraction"),
    (("--count", "1", "--seed", "-1"), "--seed"),
    (("--count", "1", "--image-scale", "0"), "image_scale"),
    (("--count", "1", "--workers", "0"), "--workers"),
])
def test_synth_bad_values_exit_2_with_one_line(tmp_path: Path, args: tuple, word: str) -> None:
    line = _one_line_error(_cli("synth", "--out", str(tmp_path / "d"), *args, hide_torch=True))
    assert line.startswith("stereo-rcnn synth: error:") and word in line
    assert not (tmp_path / "d" / "training").exists()


def test_synth_runs_without_torch(tmp_path: Path) -> None:
    out = tmp_path / "d"
    # in worker processes too
    res = _cli("synth", "--out", str(out), "--count", "3", "--seed", "7", "--image-scale", "0.25",
               "--no-progress", "--workers", "2", hide_torch=True)
    assert res.returncode == 0, res.stderr
    for sub, ext in (("image_2", "png"), ("image_3", "png"), ("label_2", "txt"), ("calib", "txt")):
        assert sorted(p.name for p in (out / "training" / sub).iterdir()) == [f"00000{i}.{ext}" for i in range(3)]
    ids = (out / "ImageSets" / "train.txt").read_text().split() + (out / "ImageSets" / "val.txt").read_text().split()
    assert sorted(ids) == ["000000", "000001", "000002"]
    assert (out / "synth.json").is_file() and "wrote 3 frames" in res.stdout
    # a second run into the same folder is refused (one line), unless --overwrite
    assert "not empty" in _one_line_error(_cli("synth", "--out", str(out), "--count", "1", hide_torch=True))
    res = _cli("synth", "--out", str(out), "--count", "1", "--image-scale", "0.25", "--overwrite",
               "--no-progress", hide_torch=True)
    assert res.returncode == 0, res.stderr
    assert len(list((out / "training" / "image_2").iterdir())) == 1
