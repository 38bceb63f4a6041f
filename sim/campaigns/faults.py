"""The network fault rows of the runtime's acceptance, as config overrides of the paper
scenario, and the safety check every run of a row must pass.

One table serves the one-process campaign, the multi-process campaign and `rdv campaign`.
"""

from __future__ import annotations

from pathlib import Path

from agents.shaper import ge_from_loss_and_burst


def _ge(loss: float, burst: float) -> str:
    p, r = ge_from_loss_and_burst(loss, burst)
    return f"comm.network={{default={{ge_p={p}, ge_r={r}}}}}"


# Row 10's changes: (step, model update). In one process they are scheduled through
# comm.network_changes; through real processes they are sent to the running shaper's control
# key, with the same steps, so both runs see the same network.
LIVE_CHANGES: tuple[tuple[int, dict], ...] = (
    (6, {"default": {"loss": 0.5}}),
    (14, {"default": {"loss": 0.0, "delay_ms": 300}}),
)

LIVE = "10_changed_live"  # the row whose network is changed while the run goes

ROWS: dict[str, tuple[str, ...]] = {
    "1_no_loss": ("comm.silent=[]",),
    "2_paper": (),
    "3_bernoulli_30": ("comm.network={default={loss=0.3}}",),
    "4_ge_30_burst_5": (_ge(0.3, 5.0),),
    "5_ge_50": (_ge(0.5, 5.0),),
    "6_delay_300_100": ("comm.network={default={delay_ms=300, jitter_ms=100}}",),
    "7_reorder_20_dup_5": ("comm.network={default={delay_ms=300, jitter_ms=100, reorder=0.2, "
                           "duplicate=0.05}}",),
    "8_partition_5s": ("comm.network={blackouts=[{agent='f3', from_step=8, until_step=33}]}",),
    "9_two_silent": ("comm.silent=[{agent='f2', from_step=0}, {agent='f5', from_step=0}]",),
    "10_changed_live": ("comm.network_changes=[{at_step=6, network={default={loss=0.5}}}, "
                        "{at_step=14, network={default={loss=0.0, delay_ms=300}}}]",),
}

# Known and open, per (row, seed), marked xfail (strict) by the tests, each with its measured
# figures: the bar stays (R, h_C >= -0.05 m).
KNOWN: dict[tuple[str, int], str] = {}

MIN_DISTANCE_R = 1.0  # true pairwise distance, between steps included, in units of R: the paper's R
MIN_HC_M = -0.05       # true funnel margin h_C


def violations(m: dict) -> list[str]:
    """What a run's metrics break of the fault rows' acceptance (empty: it passed)."""
    out = []
    if m["outcome"] not in ("landed", "safe_hold"):
        out.append(f"outcome {m['outcome']} (last landing step {m['last_landing_step']})")
    if m["min_pair_distance_m"] < MIN_DISTANCE_R * m["R"]:
        out.append(f"min pair distance {m['min_pair_distance_m']:.3f} m < "
                   f"{MIN_DISTANCE_R} R ({m['min_pair']})")
    if m["min_hc"] < MIN_HC_M:
        out.append(f"min h_C {m['min_hc']:+.3f} m < {MIN_HC_M} m")
    return out


def send_live_changes(port: int, run: str, replies: list, stop) -> None:
    """Row 10's changes, sent to the running shaper's control key (on the router at
    127.0.0.1:`port`) as soon as it answers; its replies are appended to `replies`. Returns
    when all are sent or `stop` (a threading.Event) is set."""
    import json
    import time

    from agents import wire
    from agents.bus import open_client

    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        for at, network in LIVE_CHANGES:
            req = json.dumps({"network": network, "at_step": at}).encode()
            end = time.monotonic() + 60
            while not stop.is_set() and time.monotonic() < end:
                got = bus.get(wire.key_shaper_config(run), req, timeout_s=1.0)
                if got:
                    replies.append(json.loads(got[0]))
                    break
                time.sleep(0.1)


def run_row_processes(config: Path, row: str, seed: int, out: Path,
                      overrides: tuple[str, ...] = (), run: str | None = None):
    """One fault row through real processes on loopback: (metrics, launch result, the
    shaper's replies to row 10's live changes). Row 10 is run on the clean network, its
    changes sent to the running shaper (`send_live_changes`)."""
    import threading

    from agents.bus import free_port
    from agents.config import load_config
    from sim.analysis.metrics import compute_metrics
    from sim.runtime.launch import launch

    live = row == LIVE
    over = (*overrides, *(() if live else ROWS[row]))
    cfg = load_config(config, over, seed=seed)
    argv = [str(config), "--seed", str(seed)] + [a for o in over for a in ("--set", o)]
    port, run = free_port(), run or f"row{row.split('_')[0]}s{seed}"
    replies: list = []
    stop = threading.Event()
    sender = threading.Thread(target=send_live_changes, args=(port, run, replies, stop))
    if live:
        sender.start()
    try:
        res = launch(cfg, argv, out, timeout_s=300, step_timeout_s=60, run=run, port=port)
    finally:
        stop.set()
        if sender.is_alive():
            sender.join(timeout=10)
    m = compute_metrics(res.record, cfg.to_dict(), res.messages, res.links)
    return m, res, replies
