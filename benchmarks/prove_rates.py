"""Error rates of ``diagnose`` over several ``prove`` runs pooled (more seeds, more rungs).

Run: ``python benchmarks/prove_rates.py OUT RUN1/prove.json RUN2/prove.json ...``: the records
of every run are pooled and scored again (``diagnose.prove.score``: top-1, false positives,
pairs, detection curves, confusion); writes ``OUT/prove_rates.json`` (a ``prove`` document), ``OUT/confusion.png`` and
``OUT/detection.png`` (never over existing files) and prints the summary.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from halfcar_opt.diagnose import prove
from halfcar_opt.outputs import check_folder
from halfcar_opt.plots.prove import plot_confusion, plot_detection
from halfcar_opt.results import write_json


def _same(runs: list[dict], key: str) -> float | None:
    """The runs' common value of ``key`` (None when they differ)."""
    values = {run.get(key) for run in runs}
    return values.pop() if len(values) == 1 else None


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    out = check_folder(argv[0], False, "OUT")
    runs = [json.loads(Path(p).read_text()) for p in argv[1:]]
    rows = [r for run in runs for r in run["records"]]
    rates = prove.score(rows)
    summary = {
        "records": rows,
        **rates,
        "accuracy": rates["top1"]["rate"],
        "runs": [
            {
                "file": p,
                "seed": run["seed"],
                "settings": run.get("settings"),
                "wall_seconds": run.get("wall_seconds"),
                "load_average": run.get("load_average"),
            }
            for p, run in zip(argv[1:], runs, strict=True)
        ],
        "seed": runs[0]["seed"],
        "duration_s": _same(runs, "duration_s"),
        "fs_Hz": _same(runs, "fs_Hz"),
        "settings": {"pooled_runs": len(runs)},
        "dropped": [d for run in runs for d in run.get("dropped") or []],
        "failed": [d for run in runs for d in run.get("failed") or []],
        "warnings": prove.warnings_by_message(rows),
        "wall_seconds": sum(run.get("wall_seconds") or 0.0 for run in runs),
        "load_average": [
            max((run.get("load_average") or [0.0])[i] for run in runs) for i in range(3)
        ],
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "prove_rates.json", "prove", summary)
    plot_confusion(np.array(rates["confusion"]), rates["labels"], out / "confusion.png")
    plot_detection(rates["curves"], out / "detection.png", prove.FOUND_RATE)
    print(prove.format_summary(summary))
    print(f"({len(runs)} runs pooled; wall time is their sum, load the largest of each average)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
