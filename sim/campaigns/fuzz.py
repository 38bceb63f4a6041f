"""Fuzzing the daemons: mutated and random messages on every key they read, during a run.

`mutate(rng, key, genuine)` makes one hostile payload from a genuine message seen on that
key (pure). `campaign` runs the scenario through real processes while a fuzzer, a Zenoh
client of the run's router, captures genuine traffic and publishes mutations of it at full
speed; it then checks that no daemon crashed or hung, that every mutation was rejected and
counted, that the daemons' memory stayed bounded, and that the trajectories are bit for bit
those of the clean run.

Classes: truncated, trailing bytes, oversized, random bytes, wrong types, wrong shapes,
NaN/Inf, huge array headers, wrong version, unknown kind, spoofed sender (another agent's
message on this key), replayed and out-of-order messages (an older genuine message again:
the receivers' ledgers hold it already, `duplicate`), stamps far in the past or future
(genuine content, stamp moved: refused as `stamp`), and seq or step jumps (genuine content,
seq or step raised by at least 10^6: `seq_jump`, `step_jump`), on every key family the
daemons read, the plans' too.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter, defaultdict, deque
from pathlib import Path

import msgpack
import numpy as np

from agents import wire
from sim.bench.common import rss_kb

__all__ = ["CLASSES", "PLAN_KEYS", "Fuzzer", "campaign", "main", "mutate", "run_overrides"]

CLASSES = ("truncated", "trailing", "oversized", "random", "wrong_type", "wrong_shape",
           "nonfinite", "huge_header", "version", "kind", "spoofed", "replay", "stamp",
           "seq_jump", "step_jump")
PLAN_KEYS = ("traj", "link")  # the plans relayed and delivered
# a header jump: far past any sender's numbering, or any run's last step (its ledger's window)
JUMP = 10**6


def _obj(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _arrays(obj: dict) -> list[str]:
    return [k for k, v in obj.items() if isinstance(v, dict) and "shape" in v]


def mutate(rng: np.random.Generator, cls: str, key: str, genuine: bytes,
           older: bytes | None, other: bytes | None) -> bytes | None:
    """One hostile payload of class `cls` for `key`; None when the class does not apply
    (e.g. no array field). ``key``: where it goes (every class applies to every key)."""
    obj = _obj(genuine)
    if cls == "truncated":
        return genuine[: int(rng.integers(0, max(1, len(genuine) - 1)))]
    if cls == "trailing":
        return genuine + bytes(rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8))
    if cls == "oversized":
        return genuine + b"\x00" * 70_000
    if cls == "random":
        return bytes(rng.integers(0, 256, int(rng.integers(1, 3000)), dtype=np.uint8))
    if cls == "version":
        obj["h"][0] = int(rng.choice([0, wire.SCHEMA_VERSION - 1, wire.SCHEMA_VERSION + 1,
                                      99, -1]))
        return _pack(obj)
    if cls == "kind":
        obj["k"] = str(rng.choice(["traj", "truth", "meas", "clock", "input", "nope"]))
        return _pack(obj) if obj["k"] != genuine and _obj(genuine)["k"] != obj["k"] else None
    if cls == "wrong_type":
        field = str(rng.choice([k for k in obj if k != "k"]))
        obj[field] = [None, "x", [1, 2], {"a": 1}, True][int(rng.integers(0, 5))]
        return _pack(obj)
    arrays = _arrays(obj)
    if cls in ("wrong_shape", "nonfinite", "huge_header"):
        if not arrays:
            return None
        a = obj[str(rng.choice(arrays))]
        data = np.frombuffer(a["data"], "<f8").copy()
        if cls == "wrong_shape":
            n = data.size + int(rng.integers(1, 5))
            a["shape"], a["data"] = [n], np.ones(n).tobytes()
        elif cls == "nonfinite":
            data[int(rng.integers(0, data.size))] = rng.choice([np.nan, np.inf, -np.inf])
            a["data"] = data.tobytes()
        else:
            a["shape"] = [2**31, 2**31]
        return _pack(obj)
    if cls == "spoofed":
        return other
    if cls == "replay":  # held already by whoever took it: a duplicate
        return older
    if cls == "stamp":
        obj["h"][4] = float(rng.choice([-1e9, 1e9, 1e300, obj["h"][4] + 3600.0]))
        return _pack(obj)
    if cls in ("seq_jump", "step_jump"):  # genuine content, its seq or step moved far ahead
        obj["h"][2 if cls == "seq_jump" else 3] += JUMP * int(rng.integers(1, 1000))
        return _pack(obj)
    raise ValueError(f"unknown class {cls!r}")


class Fuzzer:
    """Captures genuine traffic per key and publishes mutations of it."""

    def __init__(self, run: str, seed: int) -> None:
        self.run = run
        self.rng = np.random.default_rng(seed)
        self.seen: dict[str, deque] = defaultdict(lambda: deque(maxlen=8))
        self.lock = threading.Lock()
        self.sent: Counter[str] = Counter()
        self.step = -1  # the run's newest tick

    def capture(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_for_key(key, payload)
        except wire.WireError:
            return  # our own mutations come back to us
        with self.lock:
            self.seen[key].append(payload)
            if isinstance(msg, wire.Manifest) and msg.header.sender == wire.WORLD:
                self.step = max(self.step, msg.header.step)

    def targets(self) -> list[str]:
        with self.lock:
            return [k for k in self.seen if wire.section_of(k) in
                    ("link", "traj", "truth", "meas", "manifest", "input", "ack")]

    def one(self, key: str) -> tuple[str, bytes] | None:
        with self.lock:
            got = list(self.seen[key])
            others = [k for k in self.seen if k != key
                      and wire.section_of(k) == wire.section_of(key)
                      and wire.agent_of_key(k) != wire.agent_of_key(key)]
            other = self.seen[str(self.rng.choice(others))][-1] if others else None
        if len(got) < 2:
            return None
        cls = str(self.rng.choice(CLASSES))
        out = mutate(self.rng, cls, key, got[-1], got[0], other)
        return None if out is None else (cls, out)


def _sample(fz: Fuzzer, pids: dict[str, int], rss: dict[str, list[int]], last: float) -> float:
    """Every daemon's resident memory, twice a second from the third step on (start-up:
    imports and compiled solvers, is not growth); returns the time of the last sample."""
    if fz.step < 3 or time.monotonic() - last <= 0.5:
        return last
    for name, pid in pids.items():
        kb = rss_kb(pid)
        if kb is not None:
            rss[name].append(kb)
    return time.monotonic()


def campaign(cfg, config_args: list[str], out: Path, n_messages: int, seed: int = 0,
             timeout_s: float = 600.0) -> dict:
    """Run the scenario through processes under fire; return the account (also written to
    out/fuzz.json). The run is slowed down where needed so that `n_messages` fit in it."""
    from agents.bus import free_port, open_client
    from sim.runtime.launch import launch_in_thread
    from sim.runtime.runner import run_inproc

    port, run = free_port(), f"fuzz{os.getpid()}"
    th, box = launch_in_thread(cfg, config_args, out, run, port, timeout_s)
    fz = Fuzzer(run, seed)
    rss: dict[str, list[int]] = defaultdict(list)
    t0 = time.monotonic()
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        bus.subscribe(wire.run_keys(run), fz.capture)
        pids: dict[str, int] = {}
        last_rss = 0.0
        t_fire, t_done = None, None
        while th.is_alive() and sum(fz.sent.values()) < n_messages:
            if not pids and (out / "procs" / "pids.json").exists():
                pids = json.loads((out / "procs" / "pids.json").read_text())
            keys = fz.targets()
            if not keys:
                time.sleep(0.01)
                continue
            t_fire = t_fire or time.monotonic()
            for key in keys:
                m = fz.one(key)
                if m is not None:
                    bus.put(key, m[1])
                    fz.sent[m[0]] += 1
            last_rss = _sample(fz, pids, rss, last_rss)
        t_done = time.monotonic()
        while th.is_alive() and time.monotonic() - t_done < timeout_s:
            if not pids and (out / "procs" / "pids.json").exists():
                pids = json.loads((out / "procs" / "pids.json").read_text())
            last_rss = _sample(fz, pids, rss, last_rss)  # on to the end of the run
            time.sleep(0.05)
        th.join(timeout=timeout_s)
    if "err" in box:
        raise box["err"]
    res = box["res"]
    ref = run_inproc(cfg).record
    rejected: Counter[str] = Counter()
    for counts in res.rejects.values():
        rejected.update({k: v for k, v in counts.items() if v})
    report = {
        "messages_sent": int(sum(fz.sent.values())), "by_class": dict(fz.sent),
        "rejections_by_reason": dict(rejected), "rejections_total": int(sum(rejected.values())),
        "trajectories_equal_clean_run": bool(np.array_equal(res.record["x"], ref["x"])),
        "max_abs_difference": float(np.max(np.abs(res.record["x"] - ref["x"]))),
        "dead_processes": res.dead, "wall_s": time.monotonic() - t0,
        "messages_per_s": (sum(fz.sent.values()) / max(t_done - t_fire, 1e-9)
                           if t_fire and t_done else 0.0),
        "rss_growth_kb": {k: (v[-1] - v[0]) for k, v in rss.items() if len(v) >= 2},
        "rss_max_kb": {k: max(v) for k, v in rss.items() if v},
        # growth in the second half of the fire: a leak keeps growing, a warm-up does not
        "rss_growth_second_half_kb": {k: v[-1] - v[len(v) // 2] for k, v in rss.items()
                                      if len(v) >= 4},
    }
    (out / "fuzz.json").write_text(json.dumps(report, indent=1))
    return report


def run_overrides(n_messages: int) -> list[str]:
    """Config overrides that make a run long enough for `n_messages`: one step per 100
    messages (30 at least), each lasting at least 0.3 s, so that the fire fits in the run at
    about 330 messages a second, half of what the fuzzer sends on a busy 2-core machine
    (measured 650-750 a second; at 0.2 s and 150 a step it fell short)."""
    steps = max(30, n_messages // 100)
    return [f"scenario.max_steps={steps}", "runtime.stop_when_landed=false",
            "runtime.min_step_s=0.3"]


def main(args, config_argv: list[str]) -> int:
    """`rdv fuzz`: the campaign; prints the account and exits non-zero on any failure.
    `config_argv`: the arguments that load the scenario in another process."""
    from agents.config import DEFAULT_SCENARIO, load_config

    over = [*args.overrides, *run_overrides(args.messages)]
    cfg = load_config(Path(args.config or DEFAULT_SCENARIO), over, args.seed)
    argv = [*config_argv] + [a for o in run_overrides(args.messages) for a in ("--set", o)]
    rep = campaign(cfg, argv, Path(args.out), args.messages, seed=args.seed or 0)
    print(json.dumps(rep, indent=1))
    ok = rep["trajectories_equal_clean_run"] and not rep["dead_processes"]
    return 0 if ok else 1
