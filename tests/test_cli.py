"""The command line starts light: building the parser (``--help``, ``derive``) loads no heavy library."""

from __future__ import annotations

import subprocess
import sys


def test_parser_loads_no_heavy_library():
    code = (
        "import sys; from halfcar_opt.cli import build_parser; build_parser(); "
        "print(','.join(m for m in ('pandas', 'casadi', 'scipy', 'matplotlib', 'sympy') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == ""
