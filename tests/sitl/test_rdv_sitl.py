"""`rdv sitl` against the real binary (``RDV_ARDUCOPTER``; skipped without it): two instances
for the paper scenario's first two followers, each in its own directory, homes on the start
circle, alive while the command lives and gone once it is stopped by PID. No client connects,
so neither boots: a few seconds."""

from __future__ import annotations

import json
import os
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


def test_rdv_sitl_starts_instances_on_the_circle_and_stops_them(tmp_path: Path) -> None:
    binary = _binary()
    out = tmp_path / "sitl"
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "sitl", "--binary", str(binary),
                             "--dir", str(out), "--followers", "2", "--max-s", "60"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        listing = out / "sitl.json"
        for _ in range(300):  # 30 s at most
            if listing.exists() or proc.poll() is not None:
                break
            time.sleep(0.1)
        assert listing.exists(), proc.communicate(timeout=10)
        info = json.loads(listing.read_text())["instances"]
        assert [i["sysid"] for i in info] == [1, 2]
        assert info[1]["instance"] == info[0]["instance"] + 1
        assert all(_alive(i["pid"]) for i in info)
        assert len({i["dir"] for i in info}) == 2
        assert all((Path(i["dir"]) / "sitl.out").exists() for i in info)
        assert info[0]["home"] != info[1]["home"]
        assert "FS_OPTIONS 0.0" in (Path(info[0]["dir"]) / "extra.parm").read_text()
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=20)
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
