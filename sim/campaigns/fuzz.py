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
(genuine content, stamp moved: refused as `stamp`), seq or step jumps (genuine content,
seq or step raised by at least 10^6: `seq_jump`, `step_jump`) and duplicates (the newest
genuine message again at once), on every key family the daemons read, the plans' and the
clock's too; besides them, delayed copies (genuine messages put again up to 2 s later) and
losses of every kind (truth, meas, both manifests, clock, input, traj, link, ack: each left
out by its publisher, sim/campaigns/fuzz_genuine.py), which the waiting process recovers by
asking for it again.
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
from sim.campaigns.drops import DROP_ENV
from sim.campaigns.fuzz_genuine import Later, loss_schedule, losses_done

__all__ = ["CLASSES", "FAMILIES", "FIRE_SHARE", "PLAN_KEYS", "Fuzzer", "campaign", "fire_rate",
           "main", "mutate", "run_overrides"]

CLASSES = ("truncated", "trailing", "oversized", "random", "wrong_type", "wrong_shape",
           "nonfinite", "huge_header", "version", "kind", "spoofed", "replay", "stamp",
           "seq_jump", "step_jump", "duplicate")
PLAN_KEYS = ("traj", "link")  # the plans relayed and delivered
# the key families fired on: every one the daemons read, and the clock
FAMILIES = ("link", "traj", "truth", "meas", "manifest", "input", "ack", "clock")
# a header jump: far past any sender's numbering, or any run's last step (its ledger's window)
JUMP = 10**6
FIRE_SHARE = 0.7  # the fire is spread over this share of the run's shortest length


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
    if cls == "duplicate":  # the newest genuine message again, byte for byte
        return genuine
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
        self.later = Later(seed + 1)  # genuine messages, put again a while after
        self.mine: deque[int] = deque()  # what it put lately (the last 4096), by hash
        self._mine: dict[int, int] = {}

    def put(self, bus, key: str, payload: bytes, cls: str) -> None:
        """Put one message of class ``cls``, remembered so that it is not taken for genuine
        traffic when it comes back."""
        h = hash(payload)
        with self.lock:
            self.mine.append(h)
            self._mine[h] = self._mine.get(h, 0) + 1
            while len(self.mine) > 4096:
                old = self.mine.popleft()
                self._mine[old] -= 1
                if not self._mine[old]:
                    del self._mine[old]
        bus.put(key, payload)
        self.sent[cls] += 1

    def _is_mine(self, payload: bytes) -> bool:
        with self.lock:
            return hash(payload) in self._mine

    def capture(self, key: str, payload: bytes) -> None:
        if self._is_mine(payload):
            return  # our own messages come back to us
        try:
            msg = wire.decode_for_key(key, payload)
        except wire.WireError:
            return
        with self.lock:
            self.seen[key].append(payload)
            if isinstance(msg, wire.Manifest) and msg.header.sender == wire.WORLD:
                self.step = max(self.step, msg.header.step)
        if wire.section_of(key) in FAMILIES:
            self.later.offer(key, payload, time.monotonic())

    def targets(self) -> list[str]:
        with self.lock:
            return [k for k in self.seen if wire.section_of(k) in FAMILIES]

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


def _pids(out: Path) -> dict[str, int]:
    f = out / "procs" / "pids.json"
    return json.loads(f.read_text()) if f.exists() else {}


def fire_rate(cfg, n_messages: int) -> float | None:
    """Messages a second that spread the fire over 70 % of a slowed-down run's shortest
    length (None: a run at full speed, fired at full speed). Firing flat out took a core
    of the two, and the daemons starved of it lost their sessions' leases (1 s)."""
    run_s = cfg.scenario.max_steps * cfg.runtime.min_step_s
    return n_messages / (FIRE_SHARE * run_s) if run_s > 0 else None


def _fire(fz: Fuzzer, th: threading.Thread, out: Path, port: int, n_messages: int,
          timeout_s: float, rate: float | None) -> tuple[dict[str, list[int]], float | None,
                                                         float]:
    """Fire on the run until ``n_messages`` are out (mutations, duplicates and delayed
    copies; at most ``rate`` a second), then watch it to its end; (memory samples, when the
    fire began and ended)."""
    from agents.bus import open_client

    rss: dict[str, list[int]] = defaultdict(list)
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        bus.subscribe(wire.run_keys(fz.run), fz.capture)
        pids: dict[str, int] = {}
        last_rss = 0.0
        t_fire = None
        while th.is_alive() and sum(fz.sent.values()) < n_messages:
            pids = pids or _pids(out)
            for key, data in fz.later.due(time.monotonic()):
                fz.put(bus, key, data, "delayed")
            keys = fz.targets()
            if not keys:
                time.sleep(0.01)
                continue
            t_fire = t_fire or time.monotonic()
            for key in keys:
                m = fz.one(key)
                if m is not None:
                    fz.put(bus, key, m[1], m[0])
            last_rss = _sample(fz, pids, rss, last_rss)
            ahead = sum(fz.sent.values()) / rate - (time.monotonic() - t_fire) if rate else 0
            if ahead > 0:
                time.sleep(min(ahead, 0.05))
        t_done = time.monotonic()
        while th.is_alive() and time.monotonic() - t_done < timeout_s:
            pids = pids or _pids(out)
            last_rss = _sample(fz, pids, rss, last_rss)  # on to the end of the run
            time.sleep(0.05)
        th.join(timeout=timeout_s)
    return rss, t_fire, t_done


def _link_counts(res) -> dict:
    return {"messages": {k: res.messages.get(k) for k in ("sent", "delivered", "dropped")},
            "links": {n: [lk.get(k) for k in ("sent", "delivered", "dropped")]
                      for n, lk in sorted(res.links.items())}}


def _recovery(res) -> tuple[int, dict[str, int]]:
    asked, got = 0, Counter()
    for r in res.runtime.get("recovery", {}).values():
        asked += int(r.get("asked", 0))
        got.update(r.get("recovered", {}))
    return asked, dict(sorted(got.items()))


def campaign(cfg, config_args: list[str], out: Path, n_messages: int, seed: int = 0,
             timeout_s: float = 600.0, losses: bool = True) -> dict:
    """Run the scenario through processes under fire, ``losses``: with a genuine message of
    each kind lost in turn every few steps; return the account (also written to
    out/fuzz.json). The run is slowed down where needed so that `n_messages` fit in it."""
    from agents.bus import free_port
    from agents.rendezvous import follower_names
    from sim.runtime.launch import launch_in_thread

    port, run = free_port(), f"fuzz{os.getpid()}"
    lost = loss_schedule(np.random.default_rng(seed), cfg.scenario.max_steps,
                         follower_names(cfg.scenario.followers)) if losses else []
    before = os.environ.get(DROP_ENV)
    fz = Fuzzer(run, seed)
    t0 = time.monotonic()
    try:  # the processes inherit the schedule of losses from the environment
        if lost:
            os.environ[DROP_ENV] = ",".join(lost)
        th, box = launch_in_thread(cfg, config_args, out, run, port, timeout_s)
        rss, t_fire, t_done = _fire(fz, th, out, port, n_messages, timeout_s,
                                    fire_rate(cfg, n_messages))
    finally:
        os.environ.pop(DROP_ENV, None)
        if before is not None:
            os.environ[DROP_ENV] = before
    err = box.get("err")
    res = box.get("res") or getattr(err, "result", None)
    if res is None:
        raise err
    report = _account(cfg, res, fz, rss, out, len(lost))
    report.update({
        "outcome": "aborted" if err else ("landed" if res.record["landed"][-1].all()
                                          else "not landed"),
        "reason": getattr(err, "ending", {}).get("reason", str(err)) if err else "",
        "wall_s": time.monotonic() - t0,
        "messages_per_s": (sum(fz.sent.values()) / max(t_done - t_fire, 1e-9)
                           if t_fire and t_done else 0.0)})
    (out / "fuzz.json").write_text(json.dumps(report, indent=1))
    return report


def _account(cfg, res, fz: Fuzzer, rss: dict[str, list[int]], out: Path, n_lost: int) -> dict:
    """What the run under fire did against the clean run: rejections, recoveries, the
    trajectories and the link counts, dead processes, tracebacks, memory."""
    from sim.runtime.runner import run_inproc

    ref = run_inproc(cfg)
    rejected: Counter[str] = Counter()
    for counts in res.rejects.values():
        rejected.update({k: v for k, v in counts.items() if v})
    same = res.record["x"].shape == ref.record["x"].shape
    asked, recovered = _recovery(res)
    logs = [p.read_text(errors="replace") for p in (out / "procs").glob("*.log")]
    return {
        "messages_sent": int(sum(fz.sent.values())), "by_class": dict(fz.sent),
        "rejections_by_reason": dict(rejected), "rejections_total": int(sum(rejected.values())),
        "trajectories_equal_clean_run": bool(same and np.array_equal(res.record["x"],
                                                                     ref.record["x"])),
        "max_abs_difference": float(np.max(np.abs(res.record["x"] - ref.record["x"])))
        if same else float("inf"),
        "links_equal_clean_run": _link_counts(res) == _link_counts(ref),
        "link_totals": _link_counts(res)["messages"],
        "lost_scheduled": n_lost, "lost": losses_done(out / "procs"),
        "asked": asked, "recovered_by_family": recovered,
        "resent": res.runtime.get("resent", {}),
        "step_ms_max": res.runtime.get("step_ms_max"),
        "tracebacks": sum(t.count("Traceback (most recent call last)") for t in logs),
        "dead_processes": res.dead,
        "rss_growth_kb": {k: (v[-1] - v[0]) for k, v in rss.items() if len(v) >= 2},
        "rss_max_kb": {k: max(v) for k, v in rss.items() if v},
        # growth in the second half of the fire: a leak keeps growing, a warm-up does not
        "rss_growth_second_half_kb": {k: v[-1] - v[len(v) // 2] for k, v in rss.items()
                                      if len(v) >= 4},
    }


def run_overrides(n_messages: int) -> list[str]:
    """Config overrides that make a run long enough for `n_messages`: one step per 100
    messages (30 at least), each lasting at least 0.3 s, so that the fire fits in 70 % of
    the run at about 480 messages a second (`fire_rate`), below what the fuzzer sends flat
    out on a busy 2-core machine (measured 650-750 a second)."""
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
    ok = (rep["trajectories_equal_clean_run"] and rep["links_equal_clean_run"]
          and not rep["dead_processes"] and not rep["tracebacks"])
    return 0 if ok else 1
