"""Benchmark: time to derive and generate every backend for the shipped specs (not a test).

Run from the repository root:

    python benchmarks/bench_derive.py

Each repetition runs in a fresh subprocess (SymPy's cache would otherwise make repeats
faster than a user's first run); the figure is the median of 5 of ``derive.generate.generate``
(spec parsing, Lagrange derivation, CSE and rendering of the Python, C and Markdown backends;
nothing is written).  Results go to ``benchmarks/results/derive.json``.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "derive.json"
TARGETS_S = {"halfcar": 5.0, "fullcar": 60.0, "quartercar": 5.0, "oscillator": 5.0}
REPEATS = 5
_ONE_RUN = (
    "import sys, time; from derive.generate import generate; t = time.perf_counter(); "
    "generate(sys.argv[1]); print(time.perf_counter() - t)"
)


def time_once(name: str) -> float:
    """Seconds for one derive + generate of ``name`` in a fresh interpreter."""
    out = subprocess.run(
        [sys.executable, "-c", _ONE_RUN, name], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout
    return float(out.strip().splitlines()[-1])


def machine() -> dict[str, object]:
    """Where the figures were measured."""
    import sympy

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "sympy": sympy.__version__,
    }


def main() -> int:
    """Time each shipped spec, print a table, write the JSON; exit 1 if a target is missed."""
    results = {}
    for name, target in TARGETS_S.items():
        times = [time_once(name) for _ in range(REPEATS)]
        median = statistics.median(times)
        results[name] = {
            "median_s": round(median, 3),
            "min_s": round(min(times), 3),
            "max_s": round(max(times), 3),
            "repeats": REPEATS,
            "target_s": target,
            "meets_target": median < target,
        }
        print(
            f"{name:11s} median {median:6.2f} s  (min {min(times):.2f}, max {max(times):.2f}; "
            f"target < {target:g} s)"
        )
    payload = {
        "benchmark": "derive + generate (all backends), fresh process per repetition",
        "command": "python benchmarks/bench_derive.py",
        "machine": machine(),
        "results": results,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0 if all(r["meets_target"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
