"""Conformance: the same scripted ground-station sessions (pymavlink, MAVSDK, MAVProxy on a
pty) against the emulated autopilot and ArduCopter, compared answer for answer
(docs/AUTOPILOT.md, "Conformance with ArduCopter").

The emulator side always runs, compared with ArduCopter 4.5.6's answers as recorded from its
SITL (arducopter_4_5_6.json). With ``RDV_ARDUCOPTER=<arducopter binary>`` every session also
runs against a live SITL (booted once for the module) and the emulator is compared with that;
``RDV_CONFORMANCE_RECORD=1`` then rewrites the recording; ``RDV_CONFORMANCE_REPORT=<file>``
appends each session's differences and gaps (m, deg) to that file as a JSON line. The long
sessions are marked slow; the whole run, both sides:

    RDV_ARDUCOPTER=<binary> python -m pytest tests/conformance -m "" -v
"""

from __future__ import annotations

import importlib.util
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conformance_compare import (
    KNOWN_DIFFERENCES,
    answered,
    compare,
    gaps,
    known_differences,
    load_reference,
    save_reference,
)
from conformance_mavproxy import guided_session as mavproxy_guided
from conformance_mavproxy import mission_session as mavproxy_mission
from conformance_mavsdk import action_session, mission_session, params_session
from conformance_pymavlink import guided_session, listen_session, protocol_session
from conformance_targets import Target, prepare, started

#: name -> (session, slow, what it needs installed); the SITL runs them in this order
SESSIONS: dict[str, tuple[Callable[[Target], dict[str, Any]], bool, str]] = {
    "pymavlink_protocol": (protocol_session, False, "pymavlink"),
    "pymavlink_listen": (listen_session, False, "pymavlink"),
    "mavsdk_params": (params_session, False, "mavsdk"),
    "mavproxy_guided": (mavproxy_guided, True, "MAVProxy"),
    "mavproxy_mission": (mavproxy_mission, True, "MAVProxy"),
    "pymavlink_guided": (guided_session, True, "pymavlink"),
    "mavsdk_action": (action_session, True, "mavsdk"),
    "mavsdk_mission": (mission_session, True, "mavsdk"),
}
#: the emulator runs at three times real time: every answer compared is timed in vehicle time
EMULATOR_SPEEDUP = 3.0
DOCS = Path(__file__).resolve().parents[2] / "docs" / "AUTOPILOT.md"


def run(session: str, target: Target) -> dict[str, Any]:
    """One session on one autopilot: its observations and which requests were answered."""
    prepare(target)
    mark = target.tap.mark()
    obs = SESSIONS[session][0](target)
    obs.update(answered(target.tap.since(mark)))
    return obs


@pytest.fixture(scope="module")
def arducopter(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Target | None]:
    """A live SITL for the module (it boots once, ~45 s), or None without RDV_ARDUCOPTER."""
    if not os.environ.get("RDV_ARDUCOPTER"):
        yield None
        return
    with started("arducopter", tmp_path_factory.mktemp("arducopter")) as target:
        yield target


@pytest.mark.parametrize("session", [pytest.param(s, marks=pytest.mark.slow) if slow else s
                                     for s, (_fn, slow, _need) in SESSIONS.items()])
def test_session_answers_as_arducopter(session: str, arducopter: Target | None,
                                       tmp_path: Path) -> None:
    need = SESSIONS[session][2]
    if importlib.util.find_spec(need) is None:
        pytest.skip(f"{need} is not installed (the dev extras have it)")
    if arducopter is not None:
        reference = run(session, arducopter)
        if os.environ.get("RDV_CONFORMANCE_RECORD"):
            save_reference(session, reference)
    else:
        reference = load_reference(session)
    with started("emulator", tmp_path / "emulator", speedup=EMULATOR_SPEEDUP) as emulator:
        got = run(session, emulator)
    differences = compare(got, reference)
    if os.environ.get("RDV_CONFORMANCE_REPORT"):  # a JSON line per session, for the docs
        with open(os.environ["RDV_CONFORMANCE_REPORT"], "a") as f:
            f.write(json.dumps({"session": session, "live": arducopter is not None,
                                "compared": len(set(got) | set(reference)),
                                "differences": differences,
                                "known": known_differences(got, reference),
                                "gaps": gaps(got, reference)}) + "\n")
    assert not differences, "\n".join(differences)


def test_the_known_differences_are_the_documented_ones() -> None:
    text = DOCS.read_text()
    missing = [k for k in KNOWN_DIFFERENCES if f"`{k}`" not in text]
    assert not missing, f"docs/AUTOPILOT.md's differences table lacks {missing}"
