"""Compiled NLP functions with a disk cache, so a solver's derivatives run as C, not in the
CasADi virtual machine (the exact Hessian dominates a fatrop iteration otherwise).

The C source of an NLP's functions is generated, hashed, and compiled once into a shared
library under the cache directory; every later build of the same problem (any process, any
run) loads it in milliseconds. No compiler: the interpreted functions are used instead.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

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


def compiled_library(solver: ca.Function) -> Path | None:
    """The shared library holding `solver`'s NLP functions, compiled once and cached.

    Returns None (and logs why) when no C compiler is available or compilation fails.
    """
    cc = compiler()
    if cc is None:
        log.warning("no C compiler found: NLP functions stay interpreted")
        return None
    with tempfile.TemporaryDirectory(prefix="rdv-gen-") as tmp:
        old = os.getcwd()
        os.chdir(tmp)  # generate_dependencies writes into the working directory
        try:
            src = Path(tmp) / solver.generate_dependencies("nlp.c")
        finally:
            os.chdir(old)
        code = src.read_bytes()
        key = hashlib.sha256(code + ca.__version__.encode() + " ".join(CFLAGS).encode())
        out = cache_dir() / f"nlp_{key.hexdigest()[:20]}.so"
        if out.exists():
            return out
        out.parent.mkdir(parents=True, exist_ok=True)
        part = out.with_suffix(f".{os.getpid()}.part")
        log.info("compiling NLP functions into %s (once per problem structure)", out)
        try:
            subprocess.run([cc, *CFLAGS, "-o", str(part), str(src)], check=True,
                           capture_output=True, timeout=600)
        except (OSError, subprocess.SubprocessError) as exc:
            log.warning("compiling NLP functions failed (%s): they stay interpreted", exc)
            part.unlink(missing_ok=True)
            return None
        os.replace(part, out)  # atomic: concurrent builders of one problem agree
        return out
