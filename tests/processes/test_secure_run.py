"""The paper scenario through real processes under the secure profile (`runtime.secure`):
the launcher makes the run's CA and certificates, every link is mutual TLS, the router (the
sim) enforces the access control; the run is the one-process run, to 1e-9."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from support import separation_open

from agents import wire
from agents.bus import BusConfig, ZenohBus, free_port
from agents.config import load_config
from agents.runtime.security import make_pki, tls_extra
from sim.runtime.launch import launch_in_thread
from sim.runtime.runner import run_inproc

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl")
PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
OVERRIDES = ["scenario.max_steps=12", "runtime.secure=true"]


def _client(ep: str, pki: Path, name: str) -> ZenohBus:
    return ZenohBus(BusConfig(mode="client", connect=(ep,),
                              extra=tls_extra(pki, name, listen=False)))


def test_the_paper_run_under_mutual_tls_and_access_control(tmp_path):
    cfg = load_config(PAPER, OVERRIDES, seed=1)
    args = [str(PAPER), "--seed", "1"] + [a for o in OVERRIDES for a in ("--set", o)]
    port, run = free_port(), "secure"
    ep = f"tls/127.0.0.1:{port}"
    th, box = launch_in_thread(cfg, args, tmp_path / "run", run, port)
    pki = tmp_path / "run" / "procs" / "pki"
    rogue = make_pki(tmp_path / "rogue", ["operator"], ca_name="someone-else")
    steps: list[int] = []
    end = time.monotonic() + 120
    bus = None
    while bus is None and time.monotonic() < end and th.is_alive():
        try:  # the operator's certificate, from the run's CA: it may watch the run
            bus = _client(ep, pki, "operator") if (pki / "operator.pem").exists() else None
        except Exception:
            time.sleep(0.2)
        else:
            time.sleep(0.05)
    assert bus is not None, "the operator could not connect"
    with bus:
        bus.subscribe(wire.key_clock(run), lambda k, p: steps.append(wire.decode(p).header.step))
        while not steps and time.monotonic() < end and th.is_alive():
            time.sleep(0.05)
        # a certificate from another CA is refused, and so is a plain TCP connection
        with pytest.raises(Exception, match=r"(?i)connect"):
            _client(ep, rogue, "operator")
        with pytest.raises(Exception, match=r"(?i)connect"):
            ZenohBus(BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
        # the operator may not publish a plan: the access control drops it at the router
        for _ in range(20):
            bus.put(wire.key_traj(run, "f2"), b"\x00forged")
            time.sleep(0.02)
        th.join(timeout=300)
    assert steps, "the operator heard no tick"
    assert not th.is_alive() and "err" not in box, box.get("err")
    res = box["res"]
    # nothing the operator put reached an agent (it would be counted as malformed)
    assert all(c.get("malformed", 0) == 0 for c in res.rejects.values()), res.rejects
    ref = run_inproc(cfg).record
    np.testing.assert_allclose(res.record["x"], ref["x"], rtol=0, atol=1e-9)
    assert (pki / "ca.pem").exists() and oct((pki / "f1.key").stat().st_mode & 0o777) == "0o600"


def test_the_autopilot_plant_under_mutual_tls(tmp_path):
    """The bridge connects with its own certificate: the followers' setpoints reach the
    emulated autopilots and the vehicles' telemetry comes back through the secure router
    (every step's own state from telemetry, none from truth)."""
    config = PAPER.parent / "autopilot.toml"
    sets = ["scenario.max_steps=12", "runtime.secure=true"]
    cfg = load_config(config, sets, seed=0)
    args = [str(config), "--seed", "0"] + [a for s in sets for a in ("--set", s)]
    from sim.runtime.launch import launch

    res = launch(cfg, args, tmp_path / "run", timeout_s=300, step_timeout_s=120)
    assert (tmp_path / "run" / "procs" / "pki" / "bridge.pem").exists()
    ap = res.runtime["autopilot"]
    assert len(ap["vehicles"]) == cfg.scenario.followers
    for n, v in ap["vehicles"].items():
        assert v["setpoints_accepted"] > 0 and v["bridge_forwarded"] > 0, n
        assert v["bridge_telemetry"] > 0, n
        assert v["state_from_truth_steps"] == 0, n
    d = np.linalg.norm(res.record["fine_p"][:, :, None] - res.record["fine_p"][:, None], axis=-1)
    d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
    separation_open(float(d.min()), cfg.safety.R)
