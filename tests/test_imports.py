"""Importing the package stays light and never touches matplotlib (a notebook keeps its backend).

Each check runs in a fresh interpreter, so modules other tests imported do not hide an import.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("casadi", "matplotlib", "pandas", "scipy", "sympy")


def _run(code: str) -> str:
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_import_halfcar_opt_is_light():
    """``import halfcar_opt`` loads none of the heavy dependencies (PEP 562 lazy attributes)."""
    loaded = _run(f"import sys, halfcar_opt; print([m for m in {HEAVY!r} if m in sys.modules])")
    assert loaded == "[]"


def test_no_module_imports_matplotlib_at_import_time():
    """Every runtime module imports without matplotlib; figures import it when they are built."""
    names = sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for p in (ROOT / "halfcar_opt").rglob("*.py")
        if p.name != "__main__.py"
    )
    code = (
        "import importlib, sys\n"
        f"for name in {names!r}:\n"
        "    importlib.import_module(name)\n"
        "    assert 'matplotlib' not in sys.modules, name\n"
        "print(len(sys.modules))"
    )
    assert int(_run(code)) > 0


def test_saving_a_figure_keeps_the_backend():
    """Building and saving a figure neither switches the backend nor registers it with pyplot."""
    code = (
        "import matplotlib, tempfile, pathlib\n"
        "matplotlib.use('svg')\n"
        "import matplotlib.pyplot as plt\n"
        "from halfcar_opt.plots.figures import save_figure, subplots\n"
        "fig, ax = subplots(figsize=(2, 2)); ax.plot([0, 1], [0, 1])\n"
        "out = save_figure(fig, pathlib.Path(tempfile.mkdtemp()) / 'f.png')\n"
        "assert out.read_bytes()[:4] == b'\\x89PNG'\n"
        "print(matplotlib.get_backend(), plt.get_fignums())"
    )
    assert _run(code) == "svg []"


def test_a_shipped_model_runs_without_the_derivation():
    """Loading a model whose generated code is fresh needs neither SymPy nor pandas (~1 s saved)."""
    loaded = _run(
        "import sys, halfcar_opt as hc; hc.load_model('halfcar'); "
        "print([m for m in ('sympy', 'pandas', 'matplotlib') if m in sys.modules])"
    )
    assert loaded == "[]"


def test_derive_check_needs_no_runtime_dependencies():
    """``derive --check`` (CI's first step) runs with CasADi, pandas and matplotlib unavailable."""
    blocked = "casadi", "matplotlib", "pandas"
    out = _run(
        f"import sys; sys.modules.update(dict.fromkeys({blocked!r}));"
        " from halfcar_opt.cli import main; print(main(['derive', '--check']))"
    )
    assert out.splitlines()[-1] == "0"


def test_simulate_without_out_needs_no_pandas():
    """``simulate`` printing its summary runs with pandas unavailable (~0.4 s of its start-up)."""
    out = _run(
        "import sys; sys.modules['pandas'] = None;"
        " from halfcar_opt.cli import main; print(main(['simulate', '--duration', '1']))"
    )
    assert out.splitlines()[-1] == "0"
