"""The recipes of docs/architecture.md, followed to the letter with throwaway extensions:
a new code-generation target (a backend module registered in ``derive.generate.BACKENDS``) and
a new command (a module with ``register`` listed in ``cli.COMMAND_MODULES``)."""

from __future__ import annotations

import csv
import io
import sys
import textwrap
import types

import pytest

from derive import generate as gen
from derive.lagrange import Derived
from halfcar_opt import cli


def _parameters_csv_backend() -> types.ModuleType:
    """Recipe step 1: a module ``derive/backends/<target>.py`` with ``render(derived, spec_file)``.

    This one writes the spec's parameters as CSV (name, default, unit)."""
    module = types.ModuleType("derive.backends.parameters_csv")

    def render(derived: Derived, spec_file: str) -> dict[str, str]:
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["name", "value", "unit"])
        for q in derived.spec.parameters:
            writer.writerow([q.name, repr(q.value), q.unit])
        return {"parameters.csv": out.getvalue()}

    module.render = render  # type: ignore[attr-defined]
    return module


def test_recipe_new_code_generation_target(monkeypatch, tmp_path):
    backend = _parameters_csv_backend()
    # step 2: list it in derive.generate.BACKENDS
    monkeypatch.setattr(gen, "BACKENDS", (*gen.BACKENDS, backend))
    # step 3: derive; the new file sits next to the others, written and checked like them
    generation = gen.generate(gen.SPEC_DIR / "oscillator.toml")
    text = generation.files["oscillator/parameters.csv"]
    rows = list(csv.DictReader(io.StringIO(text)))
    spec = generation.spec
    assert [r["name"] for r in rows] == [q.name for q in spec.parameters]
    assert [float(r["value"]) for r in rows] == [q.value for q in spec.parameters]
    written = gen.write(generation, tmp_path)
    assert tmp_path / "oscillator" / "parameters.csv" in written
    assert gen.stale_files(generation, tmp_path) == []
    (tmp_path / "oscillator" / "parameters.csv").write_text("edited by hand\n")
    assert gen.stale_files(generation, tmp_path) == [tmp_path / "oscillator" / "parameters.csv"]


COMMAND = '''
"""``greet``: say hello to a model (a recipe test's throwaway command)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``greet`` sub-command."""
    p = sub.add_parser("greet", help="print a model's name and its parameter count")
    p.add_argument("--spec", default="oscillator", help="shipped spec name or .toml path")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print one line; a bad spec is a UserError (exit code 2)."""
    import halfcar_opt as hc

    model = hc.load_model(args.spec)
    print(f"hello {model.name}: {model.np} parameters")
    return 0
'''


def test_recipe_new_command(monkeypatch, tmp_path, capsys):
    # step 1: a module halfcar_opt/commands/<name>.py with register(sub) and run(args)
    (tmp_path / "greet_command.py").write_text(textwrap.dedent(COMMAND))
    monkeypatch.syspath_prepend(str(tmp_path))
    # step 2: list it in cli.COMMAND_MODULES
    monkeypatch.setattr(cli, "COMMAND_MODULES", [*cli.COMMAND_MODULES, "greet_command"])
    assert cli.main(["greet", "--spec", "oscillator"]) == 0
    assert capsys.readouterr().out.strip().startswith("hello oscillator:")
    # user mistakes leave with exit code 2 and one line, never a traceback
    assert cli.main(["greet", "--spec", "no_such_spec"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "Traceback" not in err
    with pytest.raises(SystemExit):
        cli.main(["greet", "--help"])
    sys.modules.pop("greet_command", None)
