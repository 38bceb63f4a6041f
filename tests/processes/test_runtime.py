"""The distributed runtime end to end: sim, shaper and seven agents as separate processes
over real Zenoh on loopback, in lockstep."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agents.config import load_config
from sim.cli.main import main
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def test_multiprocess_lockstep_equals_inproc(tmp_path):
    """Same seed, same trajectories (to 1e-9), same landing steps: the paper scenario."""
    out = tmp_path / "mp"
    assert main(["run", str(PAPER), "--seed", "3", "--out", str(out), "-q", "--no-plots"]) == 0
    mp = dict(np.load(out / "record.npz"))
    ip = run_inproc(load_config(PAPER, seed=3)).record
    assert mp["x"].shape == ip["x"].shape
    np.testing.assert_allclose(mp["x"], ip["x"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(mp["fine_p"], ip["fine_p"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(mp["landed"], ip["landed"])
    np.testing.assert_array_equal(mp["modes"], ip["modes"])
    m = json.loads((out / "metrics.json").read_text())
    assert m["all_landed"] and m["min_pair_distance_m"] >= m["R"]
    # every process wrote its record and rejected nothing on a clean run
    procs = out / "procs"
    assert {p.name for p in procs.glob("*.npz")} >= {"sim.npz", "agent_leader.npz",
                                                      *(f"agent_f{i}.npz" for i in range(1, 7))}
    for f in procs.glob("agent_*.npz"):
        assert int(np.load(f)["rejects"].sum()) == 0, f.name


def test_a_missing_process_fails_the_run_with_a_message(tmp_path, capsys):
    """A role that cannot start (an unknown agent name is refused) ends the run, not a hang."""
    out = tmp_path / "bad"
    rc = main(["run", str(PAPER), "--out", str(out), "-q", "--no-plots",
               "--set", "scenario.max_steps=3", "--set", "comm.network={default={loss=1.5}}"])
    assert rc == 2 and "comm.network" in capsys.readouterr().err


def test_bad_messages_on_every_key_are_dropped_and_counted(tmp_path):
    """Malformed, wrongly versioned, non-finite and spoofed messages published on the keys the
    daemons read, during a run: all dropped and counted, the outcome bit for bit unchanged."""
    import threading
    import time

    import msgpack

    from agents import wire
    from agents.bus import free_port, open_client
    from sim.runtime.launch import launch

    cfg = load_config(PAPER, ["scenario.max_steps=8"], seed=1)
    args = [str(PAPER), "--seed", "1", "--set", "scenario.max_steps=8"]
    port, run = free_port(), "inject"
    box: dict = {}

    def target():
        try:
            box["res"] = launch(cfg, args, tmp_path / "run", run=run, port=port,
                                timeout_s=240, step_timeout_s=60)
        except Exception as exc:  # reported by the assertion below
            box["err"] = exc

    th = threading.Thread(target=target)
    th.start()
    good = wire.encode(wire.Trajectory(wire.Header("f1", 0, 0, 0.0), "follower",
                                       np.zeros((21, 9))))
    nan = msgpack.unpackb(good, raw=False)
    nan["states"]["data"] = np.full((21, 9), np.nan).tobytes()
    bad_version = msgpack.unpackb(good, raw=False)
    bad_version["h"][0] = 99
    payloads = [b"\x00garbage", good[:-7], good + b"\x01", msgpack.packb(nan),
                msgpack.packb(bad_version)]
    keys = [wire.key_link(run, "f2", "f3"),  # f1's plan on f3's link: a spoofed sender
            wire.key_link(run, "f4", "f1"), wire.key_truth(run, "f2"),
            wire.key_meas(run, "f3"), wire.key_manifest(run, wire.WORLD),
            wire.key_manifest(run, "shaper"), wire.key_input(run, "f5"),
            wire.key_traj(run, "f6")]
    sent = 0
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        end = time.monotonic() + 240
        while th.is_alive() and time.monotonic() < end:
            for key in keys:
                bus.put(key, payloads[sent % len(payloads)])
                sent += 1
            time.sleep(0.01)
    th.join(timeout=30)
    assert "err" not in box, box.get("err")
    res = box["res"]
    ref = run_inproc(cfg).record
    np.testing.assert_allclose(res.record["x"], ref["x"], rtol=0, atol=1e-9)
    rejected = {}
    for counts in res.rejects.values():
        for reason, n in counts.items():
            rejected[reason] = rejected.get(reason, 0) + n
    assert sent > 500
    print(f"sent {sent} bad messages; rejected {rejected}")
    assert rejected["malformed"] > 0 and rejected["version"] > 0
    assert rejected["nonfinite"] > 0 and rejected["sender"] > 0


def test_a_killed_follower_is_treated_as_silent_and_the_run_goes_on(tmp_path):
    """SIGKILL f3 mid-descent (step 14 of about 28): its liveliness loss is seen, the sim
    flies its vehicle's last plan out and then brakes it, the others predict it so (its
    plan, then its failsafe's braking) and keep their distance, and the launcher reports
    it."""
    import os
    import signal
    import threading
    import time

    from agents import wire
    from agents.bus import free_port, open_client
    from sim.analysis.metrics import compute_metrics
    from sim.runtime.launch import launch

    # slow motion (every step at least 0.2 s): killed in the pause after its input of step
    # 13, f3 never plans step 14, however fast the solves are (at full speed the kill fell
    # on step 14 or 15 by a race with its own solve)
    over = ["scenario.max_steps=45", "runtime.min_step_s=0.2"]
    cfg = load_config(PAPER, over, seed=2)
    args = [str(PAPER), "--seed", "2"] + [a for o in over for a in ("--set", o)]
    port, run = free_port(), "kill"
    box: dict = {}
    th = threading.Thread(target=lambda: box.update(res=launch(
        cfg, args, tmp_path / "run", run=run, port=port, timeout_s=240)))
    th.start()
    steps: list[int] = []
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        bus.subscribe(wire.key_clock(run), lambda k, p: steps.append(wire.decode(p).header.step))
        end = time.monotonic() + 120
        # the highest tick seen: a stalled step's sim sends older ticks again, so the last
        # one heard can be behind the run
        while (not steps or max(steps) < 13) and time.monotonic() < end and th.is_alive():
            time.sleep(0.02)
        time.sleep(0.1)
        pids = json.loads((tmp_path / "run" / "procs" / "pids.json").read_text())
        killed_mono, killed_at = time.monotonic(), max(steps) + 1  # before: seen can be at once
        os.kill(pids["f3"], signal.SIGKILL)
        th.join(timeout=240)
    assert "res" in box
    res = box["res"]
    assert set(res.dead) == {"f3"} and killed_at <= res.dead["f3"] <= killed_at + 2
    # every other follower saw f3's liveliness go within lease + 0.2 s, and from then on
    # predicted its vehicle on its last plan flown out, then braking (its failsafe)
    procs = tmp_path / "run" / "procs"
    for n in ("f1", "f2", "f4", "f5", "f6"):
        a = np.load(procs / f"agent_{n}.npz")
        seen = [s for who, s in zip(a["gone_names"], a["gone_mono_s"], strict=True)
                if who == "f3"]
        assert seen and 0.0 <= seen[0] - killed_mono <= 1.0 + 0.2, (n, seen)
        after = [str(src[3]) for st, src, mode in zip(a["step"], a["sources"], a["mode"],
                                                      strict=True)
                 if st > res.dead["f3"] + 1 and mode != "landed"]
        assert after and set(after) <= {"flyout", "brake", "deck"}, (n, set(after))
        assert after[0] == "flyout", (n, after)
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    assert m["min_pair_distance_m"] >= m["R"]
    assert m["min_hc"] >= -0.05
    others = [a for n, a in m["agents"].items() if n != "f3"]
    assert all(a["landed"] for a in others)
    assert not m["agents"]["f3"]["landed"]
    assert m["outcome"] == "safe_hold"  # f3's vehicle holds where its last plan ended


def test_rdv_router_serves_two_clients_and_stops_on_sigterm():
    import signal
    import subprocess
    import sys
    import threading
    import time

    from agents.bus import BusConfig, ZenohBus, free_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "router", "--listen", ep],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        time.sleep(1.0)
        got = threading.Event()
        with ZenohBus(BusConfig(mode="client", connect=(ep,))) as a, \
                ZenohBus(BusConfig(mode="client", connect=(ep,))) as b:
            b.subscribe("rdv/rt/**", lambda k, p: got.set() if p == b"hello" else None)
            end = time.monotonic() + 10
            while not got.is_set() and time.monotonic() < end:
                a.put("rdv/rt/x", b"hello")  # early puts are dropped until routes exist
                got.wait(0.05)
        assert got.is_set()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()


def test_without_a_shaper_agents_hear_each_other_directly(tmp_path):
    """runtime.shaper = false: no shaper process, every published plan heard (an ideal
    network), lockstep still deterministic: two runs give the same trajectories."""
    runs = []
    for k in range(2):
        out = tmp_path / f"ns{k}"
        assert main(["run", str(PAPER), "--seed", "4", "--out", str(out), "-q", "--no-plots",
                     "--set", "runtime.shaper=false"]) == 0
        runs.append(dict(np.load(out / "record.npz")))
        assert not (out / "procs" / "shaper.json").exists()
    np.testing.assert_array_equal(runs[0]["x"], runs[1]["x"])
    src = runs[0]["sources"]
    # the leader's plans are heard too: nobody predicts the boat from measurements alone
    assert not np.any(src[1:, :, 0] == "ekf")


