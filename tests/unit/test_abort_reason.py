"""What an aborted run's reason is made of (sim/runtime/launch.py, pure): the agents the sim
waited for, and each one's own last word on what its step lacked, from whom."""

from __future__ import annotations

from sim.runtime.launch import exits, last_wait, waited_for

LOG = """\
2026-12-21 05:30:01,000 agents.runtime.daemon WARNING f2: step 3 still waiting: old
2026-12-21 05:30:02,000 agents.runtime.liveness WARNING f2: shaper is gone (its token)
2026-12-21 05:30:03,000 agents.runtime.daemon WARNING f2: step 5 still waiting: the manifest \
of step 5 from shaper (truth True, measurements 1/1, copies 4/None)
2026-12-21 05:30:04,000 rdv INFO f2 done
"""


def test_the_agents_a_sim_waited_for():
    assert waited_for("sim: step 5: no input from f1, f2, f6 within 3.0 s") == ["f1", "f2",
                                                                                   "f6"]
    assert waited_for("sim: step 5: the leader is gone") == []


def test_the_last_word_of_a_waiting_agent():
    assert last_wait(LOG) == ("f2: step 5 still waiting: the manifest of step 5 from shaper "
                              "(truth True, measurements 1/1, copies 4/None)")
    assert last_wait("nothing here\n") is None


def test_exits_in_words():
    assert exits({"leader": -9, "sim": 4}) == "leader killed by SIGKILL, sim exited with 4"
