"""What every benchmark script writes: run metadata, a results JSON and a RESULTS.md block."""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``'s first ``model name``; else what ``platform``
    says, which on Linux is often empty): float results of torch's and MKL's kernels can differ
    between CPU models, so the results name it."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                if line.startswith("model name") and ":" in line:
                    return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or ""


def run_meta(**extra: Any) -> dict[str, Any]:
    """Date (UTC), commit, machine (architecture and CPU model), CPU count, Python version and
    1-minute load, plus ``extra``."""
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE
    ).stdout.strip()
    return {
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "commit": commit,
        "machine": f"{platform.machine()} {cpu_model()}".strip(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_1min": round(os.getloadavg()[0], 2),
        **extra,
    }


def mean_std(values: list[float | None]) -> tuple[float, float]:
    """Mean and sample std (ddof 1; 0 for one value) of the finite ``values`` (None and NaN
    left out); ``(nan, nan)`` when none is left."""
    kept = [float(v) for v in values if v is not None and not math.isnan(v)]
    if not kept:
        return math.nan, math.nan
    mean = sum(kept) / len(kept)
    if len(kept) == 1:
        return mean, 0.0
    return mean, math.sqrt(sum((v - mean) ** 2 for v in kept) / (len(kept) - 1))


def _plain(value: Any) -> Any:
    try:
        return float(value)  # NumPy scalars
    except (TypeError, ValueError):
        return str(value)


def write_results(name: str, meta: dict[str, Any], rows: list[dict[str, Any]]) -> Path:
    """``benchmarks/results/<name>.json`` with ``meta`` and ``rows``."""
    path = HERE / "results" / f"{name}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps({**meta, "rows": rows}, indent=2, default=_plain))
    return path


def append_block(name: str, meta: dict[str, Any], tables: list[list[str]], note: str = "") -> None:
    """Append a dated ``### name`` block with the given markdown tables to RESULTS.md."""
    title = (
        f"\n### {name} {meta['date'][:10]} (commit {meta['commit']}, {meta['machine']}, "
        f"{meta['cpus']} cpus, load {meta['load_1min']:.1f}{', ' + note if note else ''})\n"
    )
    body = "\n\n".join("\n".join(t) for t in tables)
    with open(HERE / "RESULTS.md", "a") as fh:
        fh.write(title + "\n" + body + "\n")


def replace_section(path: Path, begin: str, end: str, body: str) -> bool:
    """Replace what lies between the ``begin`` and ``end`` marker lines of ``path`` with
    ``body``. Returns False, and leaves the file alone, when the markers are missing (a section
    is added by hand, where it belongs)."""
    text = path.read_text()
    start, stop = text.find(begin), text.find(end)
    if start < 0 or stop < start:
        print(f"{path.name} has no {begin} ... {end} section; not updated", file=sys.stderr)
        return False
    path.write_text(text[:start] + begin + "\n" + body + "\n" + end + text[stop + len(end) :])
    return True
