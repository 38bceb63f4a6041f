"""`rdv sitl` against the real binary (``RDV_ARDUCOPTER``; skipped without it): two instances
for the paper scenario's first two followers, each in its own directory, homes on the start
circle, alive while the command lives and gone once it is stopped by PID. No client connects,
so neither boots: a few seconds. ``slow``: one bridge flies both to STREAMING (≈ 1 min)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _binary() -> Path:
    path = os.environ.get("RDV_ARDUCOPTER", "")
    binary = Path(path).resolve() if path else None
    if binary is None or not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.skip("RDV_ARDUCOPTER is not an executable SITL binary")
    return binary


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


def _rdv_sitl(out: Path, max_s: float) -> tuple[subprocess.Popen, list[dict]]:
    """`rdv sitl` for two followers, and its listing once written (bounded)."""
    with (out.parent / "rdv_sitl.out").open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "sitl", "--binary",
                                 str(_binary()), "--dir", str(out), "--followers", "2",
                                 "--max-s", str(max_s)],
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    listing = out / "sitl.json"
    for _ in range(300):  # 30 s at most
        if listing.exists() or proc.poll() is not None:
            break
        time.sleep(0.1)
    if not listing.exists():
        proc.kill()
        proc.wait(timeout=10)
        raise AssertionError((out.parent / "rdv_sitl.out").read_text())
    return proc, json.loads(listing.read_text())["instances"]


def test_rdv_sitl_starts_instances_on_the_circle_and_stops_them(tmp_path: Path) -> None:
    _binary()
    proc, info = _rdv_sitl(tmp_path / "sitl", 60.0)
    try:
        assert [i["sysid"] for i in info] == [1, 2]
        assert info[1]["instance"] == info[0]["instance"] + 1
        assert all(_alive(i["pid"]) for i in info)
        assert len({i["dir"] for i in info}) == 2
        assert all((Path(i["dir"]) / "sitl.out").exists() for i in info)
        assert info[0]["home"] != info[1]["home"]
        assert "FS_OPTIONS 0.0" in (Path(info[0]["dir"]) / "extra.parm").read_text()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        text = (tmp_path / "rdv_sitl.out").read_text()
        assert proc.returncode == 0 and "--base-port" in text
        for _ in range(50):
            if not any(_alive(i["pid"]) for i in info):
                break
            time.sleep(0.1)
        assert not any(_alive(i["pid"]) for i in info)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


@pytest.mark.slow
def test_one_bridge_flies_both_instances_of_rdv_sitl(tmp_path: Path) -> None:
    _binary()
    proc, info = _rdv_sitl(tmp_path / "sitl", 150.0)
    log = tmp_path / "bridge.log"
    helper = Path(__file__).with_name("sitl_bridge.py")
    with log.open("wb") as err:
        bridge = subprocess.Popen([sys.executable, str(helper), *(i["url"] for i in info),
                                   "--target", "0", "0", "3"], stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=err)
    t0 = time.time()
    try:
        streaming: dict[str, float] = {}
        for _ in range(1200):  # 120 s at most
            text = log.read_text(encoding="utf-8", errors="replace")
            assert "-> FAILED" not in text
            for m in re.finditer(r"^(\d+\.\d+) bridge\.startup (f\d)/sysid\d: \w+ -> STREAMING",
                                 text, re.M):
                streaming.setdefault(m.group(2), float(m.group(1)) - t0)
            if len(streaming) == 2 or bridge.poll() is not None:
                break
            time.sleep(0.1)
        print(f"rdv sitl, two instances: STREAMING after {streaming}")
        assert set(streaming) == {"f1", "f2"}
    finally:
        for p in (bridge, proc):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)
    assert not any(_alive(i["pid"]) for i in info)
