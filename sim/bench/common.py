"""What every benchmark (and the campaigns that measure processes) shares: the machine the
figures were measured on, how they are written, and how much memory a process holds."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

__all__ = ["machine", "rss_kb", "write_figures"]


def machine() -> dict:
    """What a benchmark's figures were measured on (written beside them)."""
    return {"python": platform.python_version(), "processor": platform.processor(),
            "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d")}


def write_figures(res: dict, md: str, out: Path) -> None:
    """A benchmark's figures: JSON at `out`, the markdown table beside it, both printed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    out.with_suffix(".md").write_text(md + "\n")
    print(md)
    print(f"written {out} and {out.with_suffix('.md')}")


def rss_kb(pid: int) -> int | None:
    """The resident memory of process `pid`, kB (None: it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None
