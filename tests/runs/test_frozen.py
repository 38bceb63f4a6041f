"""A follower's controller frozen in one process (runtime.frozen), reproducible to the bit:
what its vehicle flies, what the others believe of it, and whether the fleet keeps R and
the funnel beside it (the realtime SIGSTOP test's case, tests/realtime/test_wallclock_runs.py,
without the wall clock)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support import safety_open

from agents.config import load_config
from agents.follower import DECK_HEIGHT, DECK_HEIGHT_MAX
from sim.analysis.metrics import compute_metrics
from sim.analysis.records import write_results
from sim.campaigns.faults import violations
from sim.cli.main import main
from sim.cli.run import summary
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
FREEZE = "runtime.frozen=[{agent='f3', from_step=9, until_step=24}]"


def test_a_frozen_follower_flies_its_plan_out_and_rejoins(tmp_path):
    """f3 stops after its step 8 (as the realtime test's SIGSTOP) and wakes at 24: its
    vehicle flies its step-8 plan out, within a few cm of it; the others find it gone when
    its lease runs out (step 14) and believe it on that plan ("flyout"), as before, until
    the plan has set it down low and slow on its spot, where it rests on the deck ("deck");
    it plans on from there and lands; nobody comes closer than R, the funnel holds."""
    cfg = load_config(PAPER, [FREEZE], seed=2)
    res = run_inproc(cfg)
    rec = res.record
    i = 2
    assert list(rec["modes"][9:24, i]) == ["dead"] * 15
    assert rec["modes"][24, i] not in ("dead", "")
    plan = rec["plans"][8, i]  # (N+1, 9): step 8 + k at row k
    off = np.linalg.norm(rec["x"][9:25, i, :3] - plan[1:17, :3], axis=1)
    assert off.max() < 0.1, off  # the plan flown out, closed loop
    src = rec["sources"][:, :, 3]  # column 0 is the leader's
    others = [j for j in range(cfg.scenario.followers) if j != i]
    gone = src[14:24, others]
    # on its plan; one whose last copy of it was an older plan, used up, predicts it braking;
    # resting on the deck only where it is that low (within a measurement's noise)
    low = rec["x"][14:24, i, 2] - DECK_HEIGHT <= DECK_HEIGHT_MAX + cfg.predictor.sigma_p
    assert low[-1] and not low[0], rec["x"][14:24, i, 2]
    high = gone[~low]
    assert set(high.ravel()) <= {"flyout", "brake"} and (high == "flyout").mean() > 0.9, gone
    assert set(gone[low].ravel()) <= {"flyout", "deck"}, gone
    assert (gone[-1] == "deck").all(), gone  # at rest on its spot, before it wakes
    assert set(src[12:14, others].ravel()) <= {"shift", "plan", "spot"}  # before: its plan
    assert not {"flyout", "brake", "ekf"} & set(src[24:26, others].ravel())  # back: its plan
    m = write_results(res, tmp_path, 0.0, plots=False)  # metrics.json's content
    assert m["agents"]["f3"]["landed"] and m["all_landed"]
    assert m["agents"]["f3"]["no_controller_steps"] == 15
    assert [a["no_controller_steps"] for n, a in m["agents"].items() if n != "f3"] == [0] * 5
    assert "f3: landed" in summary(m) and "no controller for 15 steps" in summary(m)
    safety_open(m, "beside a frozen follower, one process")


def test_a_follower_frozen_past_its_plan_brakes_and_is_predicted_braking():
    """Frozen for 30 steps: its plan (20 steps) is flown out, then its vehicle brakes; the
    others predict it by the failsafe's law once the plan is used up ("brake"). Frozen
    early, so that its plan ends in the air and the others still fly."""
    a, b = 4, 34
    cfg = load_config(PAPER, [f"runtime.frozen=[{{agent='f5', from_step={a}, "
                              f"until_step={b}}}]"], seed=1)
    res = run_inproc(cfg)
    rec = res.record
    i, end = 4, a - 1 + cfg.scenario.horizon  # its last plan, of step 3, ends at step 23
    plan = rec["plans"][a - 1, i]
    off = np.linalg.norm(rec["x"][a:end + 1, i, :3] - plan[1:, :3], axis=1)
    assert off.max() < 0.1, off  # its plan, flown out
    assert rec["x"][end, i, 2] - DECK_HEIGHT > 2 * DECK_HEIGHT_MAX  # in the air
    hover = rec["x"][end + 5:b, i]
    assert np.linalg.norm(hover[:, 3:6], axis=1).max() < 0.25  # then a hover (disturbed)
    assert np.ptp(hover[:, :3], axis=0).max() < 0.5
    src, modes = rec["sources"][:, :, 5], rec["modes"]
    flying = [(t, j) for t in range(end - 3, b) for j in range(cfg.scenario.followers)
              if j != i and modes[t, j] != "landed"]
    assert flying  # someone still flies beside it
    assert all(src[t, j] == ("flyout" if t < end else "brake") for t, j in flying)
    m = compute_metrics(rec, cfg.to_dict(), res.messages)
    assert m["agents"]["f5"]["landed"]
    safety_open(m, "beside a follower frozen past its plan, one process")


def test_a_frozen_controller_is_refused_through_processes(tmp_path, capsys):
    rc = main(["run", str(PAPER), "--set", FREEZE, "--out", str(tmp_path / "r"), "-q"])
    assert rc == 2 and "runtime.frozen: one process only" in capsys.readouterr().err


#: the campaign's freezes: (agent, from_step, until_step), each over seeds 0-9
FREEZES = (("f3", 9, 24), ("f2", 5, 20), ("f5", 12, 40), ("f4", 3, 10))
#: known and open, per (agent, seed), with the measured figure; the bar stays
KNOWN_FROZEN = {
    ("f5", 8): "measured: the frozen f5's own h_C -0.058 m at step 37: frozen for 28 steps, it "
               "hovers where its plan ended while the deck drifts under it, open",
}


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("freeze", FREEZES, ids=lambda f: f"{f[0]}_{f[1]}_{f[2]}")
def test_frozen_follower_campaign(freeze, seed, request):
    """Every freeze of FREEZES over seeds 0-9 (40 runs, about 3 minutes): R and the funnel
    kept, every follower landed (with the brake at the lease's end, 24 of these 40 failed)."""
    agent, a, b = freeze
    if (agent, seed) in KNOWN_FROZEN:  # strict: a run that passes is reported
        request.node.add_marker(pytest.mark.xfail(reason=KNOWN_FROZEN[(agent, seed)],
                                                  strict=True))
    cfg = load_config(PAPER, [f"runtime.frozen=[{{agent='{agent}', from_step={a}, "
                              f"until_step={b}}}]"], seed=seed)
    res = run_inproc(cfg)
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    assert violations(m) == [], violations(m)
