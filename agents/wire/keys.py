"""The key space of a run: every Zenoh key a process of the project puts, subscribes or
watches is built here, every received key is parsed here, and what each process may put on
is allotted here (the router's access control is derived from it, agents/runtime/security.py).

Keys (``run`` and every name must match :data:`RUN_RE` / :data:`NAME_RE`)::

    rdv/<run>/traj/<agent>              Trajectory published by <agent>
    rdv/<run>/link/<dst>/<src>/traj     Trajectory from <src> delivered to <dst> by the shaper
    rdv/<run>/setpoint/<agent>          Setpoint for the bridge of <agent> (sent by <agent>)
    rdv/<run>/input/<agent>             Input <agent> applies over a step (sent by <agent>)
    rdv/<run>/status/<agent>            Status of <agent>'s last step (for live views)
    rdv/<run>/telemetry/<agent>         Telemetry of <agent>'s vehicle (sent by the bridge)
    rdv/<run>/meas/<observer>           Measurement(s) made by <observer>, of all its targets
    rdv/<run>/truth/<agent>             Truth (simulator state) of <agent>
    rdv/<run>/clock                     Clock (the step master)
    rdv/<run>/manifest/<process>        Manifest: the world's tick, the shaper's deliveries
    rdv/<run>/ack/<process>             StepAck from <process> (the world's: the run ended)
    rdv/<run>/alive/<process>           liveliness token of <process> (no payload)
    rdv/<run>/kept/<process>            queryable: the messages <process> put in its last steps
    rdv/<run>/shaper/config             queryable to change a link model while running
    rdv/<run>/mavlink/<agent>/<MSG>     a vehicle's MAVLink message, republished (msgpack map)

The sender of a message is implied by its key (:func:`agent_of_key`): the named agent or
process, the shaper's source for a delivered copy, and the world process (:data:`WORLD`) for
the keys whose segment names a subject (truth, measurements, the clock). Pure.
"""

from __future__ import annotations

from collections.abc import Callable

from agents.wire.errors import RUN_RE, WireError, check_name, check_run

__all__ = [
    "BRIDGE",
    "OPERATOR",
    "PREFIX",
    "SHAPER",
    "WORLD",
    "agent_of_key",
    "allotted",
    "any_alive",
    "any_input",
    "any_kept",
    "any_link",
    "any_status",
    "any_traj",
    "any_truth",
    "askable",
    "key_ack",
    "key_alive",
    "key_clock",
    "key_input",
    "key_kept",
    "key_link",
    "key_manifest",
    "key_mavlink",
    "key_meas",
    "key_setpoint",
    "key_shaper_config",
    "key_status",
    "key_telemetry",
    "key_traj",
    "key_truth",
    "kind_of_key",
    "link_ends",
    "links_to",
    "process_of",
    "run_keys",
    "section_of",
    "served",
]

PREFIX = "rdv"
WORLD = "sim"  # the process that owns the world publishes truth, measurements and the clock
SHAPER = "shaper"  # the network: delivers every plan copy, counts them in its manifests
BRIDGE = "bridge"  # the MAVLink bridge publishes every vehicle's telemetry
OPERATOR = "operator"  # a person's tools: may change the shaper's link model


def _key(run: str, *parts: str) -> str:
    return "/".join((PREFIX, run, *parts))


def _n(name: str) -> str:
    return check_name(name, "name")


# ----------------------------------------------------------------------------- concrete keys


def _named(section: str) -> Callable[[str, str], str]:
    """The builder of ``rdv/<run>/<section>/<name>``, the key of one agent or process."""
    def key(run: str, name: str) -> str:
        return _key(check_run(run), section, _n(name))

    key.__name__ = key.__qualname__ = f"key_{section}"
    return key


key_traj = _named("traj")            # (run, agent) -> its published plan
key_setpoint = _named("setpoint")    # (run, agent) -> its setpoint for the bridge
key_input = _named("input")          # (run, agent) -> the input it applies
key_status = _named("status")        # (run, agent) -> its last step, for live views
key_telemetry = _named("telemetry")  # (run, agent) -> its vehicle's telemetry (the bridge)
key_meas = _named("meas")            # (run, observer) -> the measurements it made
key_truth = _named("truth")          # (run, agent) -> its true state (the world)
key_manifest = _named("manifest")    # (run, process) -> its manifests (world, shaper)
key_ack = _named("ack")              # (run, process) -> its StepAck
key_alive = _named("alive")          # (run, process) -> its liveliness token
key_kept = _named("kept")            # (run, process) -> what it put in its last steps (query)


def key_link(run: str, dst: str, src: str) -> str:
    """The copy of ``src``'s plan the shaper delivers to ``dst``."""
    return _key(check_run(run), "link", _n(dst), _n(src), "traj")


def key_clock(run: str) -> str:
    return _key(check_run(run), "clock")


def key_shaper_config(run: str) -> str:
    return _key(check_run(run), "shaper", "config")


def key_mavlink(run: str, agent: str, msg_name: str) -> str:
    """A vehicle's MAVLink message, republished by the bridge (informational)."""
    if not isinstance(msg_name, str) or not msg_name.isidentifier():
        raise ValueError(f"bad MAVLink message name {msg_name!r}")
    return _key(check_run(run), "mavlink", _n(agent), msg_name)


# ----------------------------------------------------------------------------- expressions


def _every(section: str) -> Callable[[str], str]:
    """The builder of ``rdv/<run>/<section>/*``: that key of every agent or process."""
    def expr(run: str) -> str:
        return _key(check_run(run), section, "*")

    expr.__name__ = expr.__qualname__ = f"any_{section}"
    return expr


any_traj = _every("traj")    # every agent's published plan
any_input = _every("input")  # every agent's input
any_truth = _every("truth")  # every agent's true state
any_status = _every("status")  # every agent's status
any_alive = _every("alive")  # every process's liveliness token
any_kept = _every("kept")    # every process's kept messages: anyone of the run may ask


def links_to(run: str, dst: str) -> str:
    """Every plan copy the shaper delivers to ``dst``."""
    return _key(check_run(run), "link", _n(dst), "*", "traj")


def any_link(run: str) -> str:
    """Every plan copy the shaper delivers."""
    return _key(check_run(run), "link", "*", "*", "traj")


def run_keys(run: str) -> str:
    """Every key of the run."""
    return _key(check_run(run), "**")


# ----------------------------------------------------------------------------- allotment

# what each process may put on (key expressions after rdv/<run>/); an agent, its own keys
_ALLOTTED: dict[str, tuple[str, ...]] = {
    WORLD: ("meas/*", "truth/*", "clock", f"manifest/{WORLD}", f"ack/{WORLD}"),
    SHAPER: ("link/**", f"manifest/{SHAPER}", "shaper/config"),
    BRIDGE: ("telemetry/*", "mavlink/**"),
    OPERATOR: ("shaper/config",),
}
_AGENT_OWN = ("traj", "input", "setpoint", "status")


def allotted(process: str, run: str = "*") -> list[str]:
    """The key expressions ``process`` may put on (``run`` "*": any run): the world's keys
    for the sim, the deliveries for the shaper, telemetry for the bridge, the shaper's
    control key for the operator, and an agent's own plan, input, setpoint and status."""
    if run != "*":
        check_run(run)
    own = _ALLOTTED.get(process) or tuple(f"{k}/{_n(process)}" for k in _AGENT_OWN)
    return [_key(run, k) for k in own]


def askable(run: str = "*") -> list[str]:
    """The keys any process of the run may query (``run`` "*": any run): every process's
    kept messages. The shaper's control key is the operator's to ask (its allotment)."""
    if run != "*":
        check_run(run)
    return [_key(run, "kept", "*")]


def served(process: str, run: str = "*") -> list[str]:
    """The keys ``process`` may answer queries on (``run`` "*": any run): its own kept
    messages (the sim, the shaper and every agent keep their last steps; a process answers
    for nobody else), and the shaper its control key. The bridge's telemetry and the
    operator's requests are not lockstep data: nobody waits on a count of them."""
    if run != "*":
        check_run(run)
    if process in (BRIDGE, OPERATOR):
        return []
    own = [_key(run, "kept", process if process in (WORLD, SHAPER) else _n(process))]
    return own + ([_key(run, "shaper", "config")] if process == SHAPER else [])


# ----------------------------------------------------------------------------- parsing

# first segment after rdv/<run>/ -> (segments, kind tag carried, index of the sender segment
# or the process implied); only the keys that carry wire messages, and liveliness, parse
_FORMS: dict[str, tuple[int, str | None, int | str]] = {
    "traj": (2, "traj", 1),
    "link": (4, "traj", 2),
    "setpoint": (2, "setpoint", 1),
    "meas": (2, "meas", WORLD),
    "truth": (2, "truth", WORLD),
    "ack": (2, "ack", 1),
    "input": (2, "input", 1),
    "manifest": (2, "manifest", 1),
    "alive": (2, None, 1),
    "clock": (1, "clock", WORLD),
    "telemetry": (2, "telemetry", BRIDGE),
    "status": (2, "status", 1),
}


def _split(key: str) -> list[str]:
    parts = key.split("/") if isinstance(key, str) else []
    if len(parts) < 3 or parts[0] != PREFIX or RUN_RE.fullmatch(parts[1]) is None:
        raise WireError("malformed", f"foreign key {key!r}")
    rest = parts[2:]
    form = _FORMS.get(rest[0])
    if form is None or len(rest) != form[0] or (rest[0] == "link" and rest[3] != "traj"):
        raise WireError("malformed", f"foreign key {key!r}")
    for i, seg in enumerate(rest[1:], start=1):
        if not (rest[0] == "link" and i == 3):
            check_name(seg, f"key segment in {key!r}")
    return rest


def agent_of_key(key: str) -> str:
    """The sender a key implies: the named agent or process for traj/setpoint/input/status/
    ack/manifest/alive, src for link keys, the bridge for telemetry, and the world process
    (:data:`WORLD`) for truth, meas and clock keys, whose segments name the subject (the
    agent measured, the observer), not the publisher."""
    rest = _split(key)
    who = _FORMS[rest[0]][2]
    return rest[who] if isinstance(who, int) else who


def kind_of_key(key: str) -> str | None:
    """The message kind tag carried on a key (None for liveliness keys)."""
    return _FORMS[_split(key)[0]][1]


def process_of(key: str) -> str:
    """The process a liveliness key (or any key ending in a name) is about: its last segment."""
    return key.rsplit("/", 1)[-1]


def link_ends(key: str) -> tuple[str, str]:
    """(dst, src) of a delivered copy's key."""
    rest = _split(key)
    if rest[0] != "link":
        raise WireError("malformed", f"{key!r} is not a delivery key")
    return rest[1], rest[2]


def section_of(key: str) -> str:
    """What a parsed key is: its first segment after rdv/<run>/ (traj, link, truth, ...)."""
    return _split(key)[0]

