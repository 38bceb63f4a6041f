"""The front door of `rdv run`: a bad config path or encoding and a bad output directory are
refused before anything runs, in one line naming the path and what is wrong, exit code 2, no
traceback (each once ended in one, and `--inproc --out FILE` after flying the whole run)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from sim.cli.main import main

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def _refused(capsys, argv: list[str], *words: str) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _run(config: Path | str, out: Path | str, *extra: str) -> list[str]:
    return ["run", str(config), "--out", str(out), "-q", "--no-plots",
            "--set", "scenario.max_steps=1", *extra]


def test_a_config_path_that_is_a_directory(tmp_path, capsys):
    _refused(capsys, _run(tmp_path, tmp_path / "out"), str(tmp_path), "is a directory")
    assert not (tmp_path / "out").exists()


def test_a_binary_config_file(tmp_path, capsys):
    f = tmp_path / "bin.toml"
    f.write_bytes(bytes(range(256)))
    _refused(capsys, _run(f, tmp_path / "out"), str(f), "binary")


def test_a_utf16_config_file(tmp_path, capsys):
    f = tmp_path / "u16.toml"
    f.write_text(PAPER.read_text(), encoding="utf-16")
    _refused(capsys, _run(f, tmp_path / "out"), str(f), "UTF-16")


def test_a_config_file_not_utf8(tmp_path, capsys):
    f = tmp_path / "latin1.toml"
    f.write_bytes('[scenario]\nname = "caf\xe9"\n'.encode("latin-1"))
    _refused(capsys, _run(f, tmp_path / "out"), str(f), "not UTF-8")


def test_a_utf8_config_with_a_byte_order_mark_is_read(tmp_path):
    from agents.config import load_config

    f = tmp_path / "bom.toml"
    f.write_text(PAPER.read_text(), encoding="utf-8-sig")
    assert load_config(f).scenario.name == "paper"


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    _refused(capsys, _run(PAPER, f), str(f), "is a file")
    assert f.read_text() == "x"


def test_out_below_a_file(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    _refused(capsys, _run(PAPER, f / "sub" / "run"), str(f), "is a file")


def test_inproc_out_is_a_file_is_refused_before_the_run(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    _refused(capsys, _run(PAPER, f, "--inproc"), str(f), "is a file")


def test_an_unwritable_out(tmp_path, capsys):
    if os.geteuid() == 0:  # root writes anywhere on a normal file system: not below /proc
        target = Path("/proc/rdv-no-such-dir/run")
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        target = ro / "run"
    try:
        _refused(capsys, _run(PAPER, target), str(target), "cannot write")
    finally:
        if os.geteuid() != 0:
            (tmp_path / "ro").chmod(0o700)
            shutil.rmtree(tmp_path / "ro")


@pytest.mark.parametrize("cmd", ["sim", "agent"])
def test_the_daemons_refuse_a_bad_config_the_same_way(tmp_path, capsys, cmd):
    argv = [cmd, *(["f1"] if cmd == "agent" else []), str(tmp_path), "--run-id", "r",
            "--router-port", "1", "--work", str(tmp_path / "w")]
    _refused(capsys, argv, str(tmp_path), "is a directory")
