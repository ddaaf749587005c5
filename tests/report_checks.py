"""What every JSON report must satisfy (issue 17): no NaN or infinity anywhere, and no standard
error below 1e-12 of its value (:func:`halfcar_opt.diagnose.report.report_problems`)."""

from __future__ import annotations

import json
from typing import Any

from halfcar_opt.diagnose.report import report_problems


def assert_trustworthy(report: Any) -> None:
    """Fail with the list of problems; also checks the report is strict JSON (no NaN tokens)."""
    problems = report_problems(report)
    assert not problems, "\n".join(problems[:20])
    json.dumps(report, allow_nan=False)
