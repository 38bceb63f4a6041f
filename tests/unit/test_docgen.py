"""The config and CLI references are generated, and the committed ones are current."""

from __future__ import annotations

from agents.config import iter_fields
from sim.cli.docgen import DOCS, autopilot_doc, cli_reference, config_reference


def test_the_config_reference_lists_every_key_and_is_current():
    text = config_reference()
    for key, *_ in iter_fields():
        assert f"| `{key}` |" in text
    assert (DOCS / "CONFIG.md").read_text() == text, "run: python -m sim.cli.docgen"


def test_the_cli_reference_covers_every_command_and_is_current():
    text = cli_reference()
    for cmd in ("run", "sim", "shaper", "agent", "router", "bridge", "campaign", "report",
                "replay", "export-mcap", "shaper-config", "bench"):
        assert f"## rdv {cmd}\n" in text
    for what in ("solve", "scale", "suite", "startup", "runtime", "autopilot"):
        assert f"### rdv bench {what}\n" in text
    assert (DOCS / "CLI.md").read_text() == text, "run: python -m sim.cli.docgen"


def test_the_autopilot_protocol_section_is_the_code_and_is_current():
    from sim.world.autopilot import EmulatedAutopilot
    from sim.world.autopilot_protocol import COMMANDS, MESSAGES

    text = (DOCS / "AUTOPILOT.md").read_text()
    assert autopilot_doc(text) == text, "run: python -m sim.cli.docgen"
    # every message and command stated has its handler, and every handler is stated
    handlers = {n[len("_on_"):].upper() for n in dir(EmulatedAutopilot) if n.startswith("_on_")}
    assert handlers == set(MESSAGES)
    commands = {n[len("_cmd_"):].upper() for n in dir(EmulatedAutopilot)
                if n.startswith("_cmd_")}
    assert commands == {name for name, _ in COMMANDS.values()}
    for name in MESSAGES:
        assert f"| {name} |" in text
