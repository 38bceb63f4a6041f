"""Clock trouble: peers whose wall clocks are skewed by +-0.5 s and +-90 s.

``RDV_CLOCK_OFFSET_S`` skews a process's ``wallclock()`` (message numbering, MAVLink
signing). Staleness is judged by step, never by a wall-clock stamp, so a skewed agent changes
nothing; a skewed MAVLink signing clock is reported (``peer_clock_offset_s``) and healed by the
protocol (the side behind adopts the larger timestamp of the first packet it accepts).

Sign convention of ``peer_clock_offset_s``: the peer's signing clock minus ours, in s (positive
when the peer is ahead). The autopilot always hears the bridge first (the bridge opens the UDP
exchange), so its value is the applied skew of the bridge relative to the autopilot; the bridge
sees ~0 when it is the one ahead (the autopilot adopted its timestamp before answering).
"""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from agents import wire
from agents.bus import ZenohBus, free_port, loopback_peer
from agents.config import BridgeCfg
from agents.runtime.inbox import Inbox
from agents.wallclock import CLOCK_OFFSET_ENV
from bridge.link import VehicleLink, VehicleStatus
from bridge.mavlink.signing import signing_timestamp_now
from bridge.mavlink.targets import PositionTargetNED
from bridge.startup import Startup
from sim.world.autopilot import EmulatedAutopilot

KEY = bytes(range(32))
PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
ENV = CLOCK_OFFSET_ENV
ACK_S = 0.5  # the link's command timeout: the start-up and the heal are counted in it
ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- MAVLink


def _autopilot(monkeypatch: pytest.MonkeyPatch, skew: float) -> EmulatedAutopilot:
    """An emulated autopilot (airborne, GUIDED, signed) whose clock is ``skew`` s off."""
    monkeypatch.setenv(ENV, str(skew))
    ap = EmulatedAutopilot(0, free_port(), signing_key=KEY,
                           start_enu=np.array([0.0, 0.0, 5.0]), airborne=True)
    monkeypatch.delenv(ENV)
    return ap


def _fly(monkeypatch: pytest.MonkeyPatch, bridge_skew: float, ap_skew: float,
         ap: EmulatedAutopilot | None = None) -> dict:
    """An emulated autopilot (made here unless given; closed only if made here) and a bridge
    link with its start-up machine, both signed, driven from this thread at wall-clock pace
    until setpoints are followed and telemetry arrives. The skews are applied through
    RDV_CLOCK_OFFSET_S while each is made."""
    own_ap = ap is None
    ap = ap or _autopilot(monkeypatch, ap_skew)
    base = ap.counters.setpoints_accepted
    monkeypatch.setenv(ENV, str(bridge_skew))
    link = VehicleLink(f"udpout:127.0.0.1:{ap.port}", 1, signing_key=KEY, name="v1")
    monkeypatch.delenv(ENV)
    status = VehicleStatus("emulator")
    machine = Startup(link, status, BridgeCfg(takeoff=False, ack_timeout_s=ACK_S))
    target = PositionTargetNED(0, 1, 0x0DF8, 0.0, 2.0, -5.0, 0.0, 0.0, 0.0,  # 2 m east
                               0.0, 0.0, 0.0, 0.0, 0.0)
    out: dict = {"telemetry": 0, "t_first_target": None}
    t0 = last = time.monotonic()
    hb_t = sp_t = -1.0
    try:
        for _ in range(20_000):  # bounded twice: iterations and 15 s
            now = time.monotonic()
            if now - t0 > 15.0:
                break
            ap.poll()
            if now - last > 0.002:
                ap.advance(min(now - last, 0.05))
                last = now
            for msg in link.recv_all():
                mtype = status.update(msg, now)
                if mtype == "COMMAND_ACK":
                    machine.on_ack(int(msg.command), int(msg.result))
                elif mtype == "LOCAL_POSITION_NED":
                    out["telemetry"] += 1
            machine.poll(now, 5.0)
            if now - hb_t >= 1.0:
                link.send_heartbeat()
                hb_t = now
            if machine.streaming and now - sp_t >= 0.05:
                link.send_target(target)
                sp_t = now
            n = ap.counters.setpoints_accepted - base
            if n and out["t_first_target"] is None:
                out["t_first_target"] = now - t0
            east = float(ap.state_enu()[0])
            if n >= 20 and out["telemetry"] >= 20 and east > 0.2:
                break
            time.sleep(0.001)
        out.update(
            seconds=time.monotonic() - t0, state=machine.state, east=float(ap.state_enu()[0]),
            accepted=ap.counters.setpoints_accepted - base, pos=status.pos_ned,
            ap_offset=ap.counters.peer_clock_offset_s, ap_rejected=ap.counters.signing_old_rejected,
            link_offset=link.peer_clock_offset_s, link_rejected=link.rejects["old_timestamp"],
            badsig=link.rejects["badsig"], unsigned=link.rejects["unsigned"])
    finally:
        link.close()
        if own_ap:
            ap.close()
    return out


def _logged_offset(rec: logging.LogRecord) -> float:
    m = re.search(r"([+-]\d+\.\d+) s", rec.getMessage())
    return float(m.group(1)) if m else float("nan")


@pytest.mark.parametrize(("bridge_skew", "ap_skew"), [
    (0.5, 0.0), (-0.5, 0.0), (90.0, 0.0), (-90.0, 0.0), (0.0, 90.0), (0.0, -90.0)])
def test_signed_link_with_a_skewed_clock_heals_and_reports_it(monkeypatch, caplog, bridge_skew,
                                                             ap_skew):
    with caplog.at_level(logging.INFO):
        r = _fly(monkeypatch, bridge_skew, ap_skew)
    warn = [rec for rec in caplog.records if rec.levelno == logging.WARNING
            and ("clock offset" in rec.getMessage() or "rejected" in rec.getMessage())]
    healed = [rec for rec in caplog.records if "accepted after adopting" in rec.getMessage()]
    if healed:
        r["heal_ms"] = 1e3 * (healed[0].created - warn[0].created)
    print(f"\nbridge skew {bridge_skew:+} s, autopilot skew {ap_skew:+} s: {r}")
    print("\n".join(rec.getMessage() for rec in warn + healed))
    rel = bridge_skew - ap_skew  # the bridge's clock minus the autopilot's
    assert r["state"] == "STREAMING", r
    assert r["accepted"] >= 20 and r["east"] > 0.2, r  # setpoints accepted and followed
    assert r["telemetry"] >= 20 and r["pos"] is not None, r  # telemetry reached the bridge
    assert r["ap_offset"] is not None and abs(r["ap_offset"] - rel) <= 0.2, r
    assert r["link_offset"] is not None and abs(r["link_offset"] - max(0.0, -rel)) <= 0.2, r
    assert r["badsig"] == 0 and r["unsigned"] == 0 and r["link_rejected"] == 0, r
    if rel < -60:  # the autopilot (ahead) refused the bridge's first, old-looking packets
        assert 1 <= r["ap_rejected"] <= 5, r
    else:
        assert r["ap_rejected"] == 0, r
    assert r["t_first_target"] is not None and r["t_first_target"] < 10 * ACK_S, r
    # the skew is reported: one warning per side that saw an offset above 0.25 s
    def warned(who: str, offset: float) -> bool:
        return any(rec.getMessage().startswith(who) and abs(_logged_offset(rec) - offset) <= 0.2
                   for rec in warn)

    assert warned("vehicle 1:", rel), [rec.getMessage() for rec in warn]
    if rel < 0:  # the bridge (behind) saw the autopilot ahead
        assert warned("v1:", -rel), [rec.getMessage() for rec in warn]
    if rel < -60:
        assert healed and r["heal_ms"] < 6e3 * ACK_S, r


def test_a_restarted_bridge_behind_a_running_autopilot_heals(monkeypatch):
    """The autopilot runs on; the bridge, 90 s behind, starts twice on the same link id (the
    same stream for the autopilot). Its second life restarts from its own clock, below the
    timestamps its first life had adopted: refused as old until it adopts the autopilot's
    timestamp again, after the first telemetry packet. The autopilot's signing clock has kept
    running meanwhile (SigningClock), so a late first contact still measures the skew."""
    ap = _autopilot(monkeypatch, 0.0)
    try:
        time.sleep(1.5)  # pymavlink's own link timestamp would stay 1.5 s behind by now
        first = _fly(monkeypatch, -90.0, 0.0, ap)
        rejected = ap.counters.signing_old_rejected
        second = _fly(monkeypatch, -90.0, 0.0, ap)
    finally:
        ap.close()
    print(f"\nfirst life {first}\nsecond life {second}")
    for r in (first, second):
        assert r["state"] == "STREAMING" and r["accepted"] >= 20 and r["telemetry"] >= 20, r
        assert abs(r["link_offset"] - 90.0) <= 0.2, r
    assert abs(first["ap_offset"] + 90.0) <= 0.2, first
    assert 1 <= rejected <= 5 and 1 <= second["ap_rejected"] - rejected <= 5, second
    assert second["t_first_target"] < 6 * ACK_S, second


def test_the_signing_clock_follows_the_skewed_wall_clock(monkeypatch):
    monkeypatch.setenv(ENV, "-90")
    behind = signing_timestamp_now()
    monkeypatch.setenv(ENV, "0")
    now = signing_timestamp_now()
    assert abs((now - behind) / 1e5 - 90.0) < 0.5
    assert abs(now / 1e5 - (time.time() - 1420070400)) < 0.5


# ----------------------------------------------------------------------------- agents


def _run_paper(tmp_path: Path, name: str, skews: dict[str, float]) -> dict[str, np.ndarray]:
    """A multi-process lockstep paper run of 12 steps; ``skews``: RDV_CLOCK_OFFSET_S by role
    (sim, shaper, leader, f1...), put in front of each role's command line (launch inherits
    the environment, so this is the one per-process hook without changing sim/launch.py)."""
    import sim.runtime.launch as launch_mod
    from sim.cli.main import main

    orig = launch_mod._cmd
    skewed: set[str] = set()

    def cmd(role, *args, **kw):
        c = orig(role, *args, **kw)
        skew = skews.get(role[-1])
        if skew is None:
            return c
        skewed.add(role[-1])
        return ["env", f"{ENV}={skew}", *c]

    launch_mod._cmd = cmd
    try:
        out = tmp_path / name
        # 3: ran to the end, not all landed yet (12 steps are too few to land)
        assert main(["run", str(PAPER), "--seed", "3", "--set", "scenario.max_steps=12",
                     "--out", str(out), "-q", "--no-plots"]) in (0, 3)
    finally:
        launch_mod._cmd = orig
    assert skewed == set(skews), skewed  # every skewed role was started with its offset
    rec = dict(np.load(out / "record.npz"))
    for f in (out / "procs").glob("agent_*.npz"):
        assert int(np.load(f)["rejects"].sum()) == 0, f.name
    return rec


def test_skewed_agents_give_the_same_trajectories(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    plain = _run_paper(tmp_path, "plain", {})
    skewed = _run_paper(tmp_path, "skewed", {"f1": 90.0, "f2": -0.5, "shaper": -90.0,
                                             "leader": 0.5})
    assert plain.keys() == skewed.keys()
    for k in ("x", "fine_p", "landed", "modes"):
        assert np.array_equal(plain[k], skewed[k]), k


PUBLISHER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from agents import wire
    from agents.bus import ZenohBus, loopback_peer
    from agents.wallclock import first_seq
    port, run, name = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    bus = ZenohBus(loopback_peer(None, [port]))
    seq = first_seq()
    for step in range(400):  # 20 s at most; the test ends it sooner
        h = wire.Header(name, seq, step, step * 0.1)
        bus.put(wire.key_status(run, name), wire.encode(wire.Status(h, "optimal", 1.0, 3, 2.0)))
        h = wire.Header(name, seq + 1, step, step * 0.1)
        bus.put(wire.key_setpoint(run, name), wire.encode(
            wire.Setpoint(h, np.array([1.0, 2.0, 3.0]), np.zeros(3), np.zeros(3), 0.0)))
        seq += 2
        time.sleep(0.05)
    bus.close()
    """
)


def test_skewed_publishers_are_accepted_by_an_inbox():
    """Two publishers, one 90 s behind and one 90 s ahead, number their messages from their
    skewed clocks: every message is accepted (none rejected as a replay or as stale)."""
    port, run = free_port(), "ck"
    inbox = Inbox()
    skews = {"f1": -90.0, "f2": 90.0}
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    children = []
    with ZenohBus(loopback_peer(port)) as bus:
        bus.subscribe(f"rdv/{run}/status/*", inbox)
        bus.subscribe(f"rdv/{run}/setpoint/*", inbox)
        try:
            t_start = time.time()
            for name, skew in skews.items():
                children.append(subprocess.Popen(
                    [sys.executable, "-c", PUBLISHER, str(port), run, name],
                    env={**env, ENV: str(skew)}, cwd=ROOT,
                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
            got: dict[str, list[wire.Message]] = {n: [] for n in skews}
            t0 = time.monotonic()
            while time.monotonic() - t0 < 15.0 and min(len(v) for v in got.values()) < 40:
                try:
                    _, msg = inbox.q.get(timeout=0.2)
                except Exception:  # queue.Empty
                    continue
                got[msg.header.sender].append(msg)
        finally:
            for c in children:
                c.terminate()
            for c in children:
                try:
                    c.wait(5.0)
                except subprocess.TimeoutExpired:
                    c.kill()
                    c.wait(5.0)
                if c.stderr is not None:
                    c.stderr.close()
    assert sum(inbox.rejects.as_dict().values()) == 0, inbox.rejects.as_dict()
    for name, skew in skews.items():
        msgs = got[name]
        assert len(msgs) >= 40, (name, len(msgs))
        first = msgs[0].header.seq / 1e6
        assert abs(first - (t_start + skew)) < 10.0, (name, first - t_start)  # the skew shows
        seqs = [m.header.seq for m in msgs]
        assert len(set(seqs)) == len(seqs)


def test_numbering_from_a_skewed_clock_is_not_judged_by_it():
    """A receiver's replay guard compares a sender's seq with that sender's own earlier ones
    only: a sender 90 s behind this process is as fresh as one 90 s ahead."""
    inbox = Inbox()
    base = int(time.time() * 1e6)
    for name, off in (("f1", -90e6), ("f2", 90e6)):
        for step in range(3):
            h = wire.Header(name, int(base + off) + step, step, step * 0.1)
            inbox(wire.key_status("ck", name), wire.encode(wire.Status(h, "optimal", 1.0, 3, 2)))
    assert inbox.q.qsize() == 6 and sum(inbox.rejects.as_dict().values()) == 0

