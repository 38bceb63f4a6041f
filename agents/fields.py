"""Config fields that carry their own rules, and the one validator of them.

A field is declared with :func:`setting` (its default, its allowed range or choices and its
meaning, kept together); :func:`check_value` checks one value against that rule, :func:`build`
makes a section from a TOML table (unknown keys and every value checked), and a section that
inherits :class:`Checked` is checked the same way when it is made in code. Every error is a
:class:`ConfigError` that names the dotted key and what was allowed. The config tree
(agents/config.py) and the shaper's link models (agents/shaper.py) are declared with it.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import typing
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

__all__ = ["Checked", "ConfigError", "build", "check_keys", "check_value", "rule_text",
           "section_type", "setting"]


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


def setting(default: Any, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, choices: tuple | None = None, doc: str = "") -> Any:
    """A config field with its validation rule kept beside its default: a number in
    [lo, hi] (``lo_open``: (lo, hi]), one of ``choices``, and what it means."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "doc": doc}
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _base_type(ftype: Any) -> tuple[str, bool]:
    """The type name of a field ("float", "list", ...) and whether None is allowed."""
    name = ftype if isinstance(ftype, str) else getattr(ftype, "__name__", str(ftype))
    parts = [p.strip() for p in name.split("|")]
    optional = "None" in parts
    return next((p for p in parts if p != "None"), "None"), optional


def _typed(key: str, kind: str, value: Any) -> Any:
    """``value`` checked (and normalised) as a value of type ``kind``."""
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
    elif kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
    elif kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
    elif kind == "dict":
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
    elif kind == "list":
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        # numbers as floats, so that equal configs hash equally (10 == 10.0)
        value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                 for v in value]
    return value


def rule_text(f: dataclasses.Field) -> str:
    """A field's rule in words: "one of a, b", "[lo, hi]", "(lo, hi]", ">= lo", "<= hi"."""
    m = f.metadata
    lo, hi = m.get("lo"), m.get("hi")
    if m.get("choices"):
        return f"one of {', '.join(map(str, m['choices']))}"
    if lo is not None and hi is not None:
        return f"{'(' if m.get('lo_open') else '['}{lo}, {hi}]"
    if lo is not None:
        return f"{'>' if m.get('lo_open') else '>='} {lo}"
    return f"<= {hi}" if hi is not None else ""


def check_value(key: str, f: dataclasses.Field, value: Any) -> Any:
    """``value`` for field ``f`` (reported as ``key``), checked against its type and rule;
    returns it normalised (ints of float fields as floats, list numbers as floats)."""
    kind, optional = _base_type(f.type)
    if value is None and optional:
        return None
    value = _typed(key, kind, value)
    meta = f.metadata
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(repr, choices))}")
    below = lo is not None and (value <= lo if meta.get("lo_open") else value < lo)
    if below or (hi is not None and value > hi):
        rng = (f"{'(' if meta.get('lo_open') else '['}{lo if lo is not None else '-inf'}, "
               f"{hi if hi is not None else 'inf'}]")
        raise ConfigError(f"{key}: {value!r} is outside the allowed range {rng}")
    return value


def check_keys(what: str, data: Any, allowed: Iterable[str]) -> None:
    """``data`` is a table whose keys are all in ``allowed`` (``what`` names it in errors)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{what or 'config'}: expected a table, got {data!r}")
    allowed = tuple(allowed)
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        where = f"{what}." if what else ""
        raise ConfigError(f"unknown key {where}{unknown[0]}; allowed: "
                          f"{', '.join(sorted(allowed))}")


def section_type(owner: type, f: dataclasses.Field) -> type | None:
    """The section class a field of ``owner`` holds, or None for a plain value."""
    t = typing.get_type_hints(owner).get(f.name) if isinstance(f.type, str) else f.type
    return t if isinstance(t, type) and dataclasses.is_dataclass(t) else None


def build(cls: type, data: Any, prefix: str = "") -> Any:
    """A ``cls`` section from the table ``data``: unknown keys refused, every value checked
    (``prefix``: the section's dotted key, for errors), nested sections built in turn."""
    check_keys(prefix, data, (f.name for f in dataclasses.fields(cls)))
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = f"{prefix}.{f.name}" if prefix else f.name
        sub = section_type(cls, f)
        kwargs[f.name] = (build(sub, data[f.name], key) if sub is not None
                          else check_value(key, f, data[f.name]))
    return cls(**kwargs)


class Checked:
    """A frozen config section that checks itself when made: every field against its rule
    (values normalised as :func:`check_value` does), then :meth:`check` for the rules that
    join fields. ``SECTION`` is its dotted key in errors."""

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            key = f"{self.SECTION}.{f.name}" if self.SECTION else f.name
            object.__setattr__(self, f.name, check_value(key, f, getattr(self, f.name)))
        self.check()

    def check(self) -> None:
        """Rules across fields (none by default); raise ConfigError naming the key."""
