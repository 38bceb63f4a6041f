"""Compiled NLP functions with a disk cache, so a solver's derivatives run as C, not in the
CasADi virtual machine (the exact Hessian dominates a fatrop iteration otherwise).

The C source of an NLP's functions is generated and compiled once into a shared library
under the cache directory, named by a fingerprint of the problem (its configuration, the
solver's options and the source of the modules that build it); every later build of the
same problem (any process, any run) loads it without generating anything. No compiler: the
interpreted functions are used instead.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import casadi as ca

log = logging.getLogger(__name__)

__all__ = ["CFLAGS", "COMPILING", "cache_dir", "compiled_library", "compiler", "fingerprint"]

CFLAGS = ("-O1", "-fPIC", "-shared")


def cache_dir() -> Path:
    """$RDV_CACHE_DIR, else $XDG_CACHE_HOME/rdv, else ~/.cache/rdv."""
    env = os.environ.get("RDV_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "rdv"


def compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


# the modules whose code decides what an NLP is (a change there is a new problem)
_BUILDERS = ("codegen.py", "config.py", "constraints.py", "models.py", "ocp.py")


def _sources_digest() -> bytes:
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in _BUILDERS:
        h.update((here / name).read_bytes())
    return h.digest()


_SOURCES = _sources_digest()


COMPILING = "compiling NLP functions"  # how a build is logged (the launcher watches for it)


def fingerprint(*parts: Any) -> str:
    """A short key naming one problem: JSON of `parts`, the builders' code, CasADi, flags."""
    h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode())
    h.update(_SOURCES + ca.__version__.encode() + " ".join(CFLAGS).encode())
    return h.hexdigest()[:20]


def compiled_library(make_solver: Callable[[], ca.Function], key: str) -> Path | None:
    """The shared library of the problem named `key`, compiled from `make_solver()`'s NLP
    functions on first use and cached.

    Returns None (and logs why) when no C compiler is available or compilation fails.
    """
    out = cache_dir() / f"nlp_{key}.so"
    if out.exists():
        return out
    cc = compiler()
    if cc is None:
        log.warning("no C compiler found: NLP functions stay interpreted")
        return None
    out.parent.mkdir(parents=True, exist_ok=True)
    # one builder per problem: the agents of a run start together and would all compile it
    with open(out.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if out.exists():
            return out
        return _build(make_solver, cc, out)


def _build(make_solver: Callable[[], ca.Function], cc: str, out: Path) -> Path | None:
    solver = make_solver()
    with tempfile.TemporaryDirectory(prefix="rdv-gen-") as tmp:
        old = os.getcwd()
        os.chdir(tmp)  # generate_dependencies writes into the working directory
        try:
            src = Path(tmp) / solver.generate_dependencies("nlp.c")
        finally:
            os.chdir(old)
        out.parent.mkdir(parents=True, exist_ok=True)
        part = out.with_suffix(f".{os.getpid()}.part")
        log.info("%s into %s (once per problem)", COMPILING, out)
        try:
            subprocess.run([cc, *CFLAGS, "-o", str(part), str(src)], check=True,
                           capture_output=True, timeout=600)
        except (OSError, subprocess.SubprocessError) as exc:
            log.warning("compiling NLP functions failed (%s): they stay interpreted", exc)
            part.unlink(missing_ok=True)
            return None
        os.replace(part, out)  # atomic: concurrent builders of one problem agree
        return out
