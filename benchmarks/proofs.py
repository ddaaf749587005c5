"""Run the end-to-end proofs left out of the default test run (``@pytest.mark.proof``).

Each takes a minute or more on a 2-core machine (Silverbox's progressive spring and raw means,
the friction stage on two records, the sparse-regression fallback, the MR damper's Bouc-Wen
replays), so the README's test command skips them to stay under 10 minutes.  Usage::

    python benchmarks/proofs.py            # all proofs, pytest-xdist -n auto
    python benchmarks/proofs.py -k silverbox

Prints the wall time and the load average before and after.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    """Run ``pytest -m proof`` from the repository root; returns pytest's exit code."""
    root = Path(__file__).resolve().parents[1]
    load0 = os.getloadavg()[0]
    start = time.perf_counter()
    code = subprocess.call(
        [sys.executable, "-m", "pytest", "-q", "-m", "proof", "-n", "auto", *argv], cwd=root
    )
    seconds = time.perf_counter() - start
    print(f"proofs: {seconds:.0f} s wall, load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    return code


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
