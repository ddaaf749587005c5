"""What every JSON report must satisfy (issue 17): no NaN or infinity anywhere, and no standard
error below 1e-12 of its value (a number below the numerical resolution is not an uncertainty)."""

from __future__ import annotations

import json
import math
from typing import Any

#: Smallest standard error relative to its value that a report may print.
SE_RELATIVE_MIN = 1e-12


def report_problems(obj: Any, path: str = "$") -> list[str]:
    """Every non-finite number and every too-small standard error in a JSON-like object."""
    out: list[str] = []
    if isinstance(obj, float):
        if not math.isfinite(obj):
            out.append(f"{path} = {obj}")
    elif isinstance(obj, dict):
        se = obj.get("stderr")
        value = obj.get("value", obj.get("coefficient"))
        if isinstance(se, int | float) and isinstance(value, int | float) and math.isfinite(se) \
                and se <= SE_RELATIVE_MIN * abs(value):
            out.append(f"{path}: stderr {se:g} below {SE_RELATIVE_MIN:g} of the value {value:g}")
        for k, v in obj.items():
            out += report_problems(v, f"{path}.{k}")
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            out += report_problems(v, f"{path}[{i}]")
    return out


def assert_trustworthy(report: Any) -> None:
    """Fail with the list of problems; also checks the report is strict JSON (no NaN tokens)."""
    problems = report_problems(report)
    assert not problems, "\n".join(problems[:20])
    json.dumps(report, allow_nan=False)
