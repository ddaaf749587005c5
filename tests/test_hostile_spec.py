"""Hostile specs (issue 16): text cannot steer generated code, names follow one rule, constants print
portably, and limits give clear errors instead of tracebacks or hangs.

Everything runs through ``derive`` (``halfcar_opt.cli.main`` or a subprocess) and the ``derive``
package; the generated Python is imported in a subprocess whose working folder is the test's tmp
folder, so that a payload such as ``touch CANARY`` would leave its file there.
"""

from __future__ import annotations

import ast
import contextlib
import io
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from derive.errors import SpecError
from derive.generate import generate, shipped_specs
from derive.names import (
    c_comment,
    c_string,
    identifier,
    md_text,
    name_problem,
    printable,
    py_comment,
)
from derive.spec import load_spec
from halfcar_opt.cli import main
from tests.fuzz.hostile import CORPUS, PAYLOADS, toml_string

ROOT = Path(__file__).resolve().parents[1]
GENERATED = ROOT / "generated"
BASE = (CORPUS / "base.toml").read_text()
CC = shutil.which("gcc") or shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on PATH")
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _with_text(payload: str) -> str:
    """The base spec with ``payload`` in every free-text field."""
    s = toml_string(payload)
    text = BASE.replace(
        'description = "Base of the hostile corpus: a 1-DOF mass on a spring, a damper port and '
        'a force input."',
        f"description = {s}\nnotes = {s}",
    )
    text = text.replace(
        'm = { value = 2.0, unit = "kg" }', f"m = {{ value = 2.0, unit = {s}, description = {s} }}"
    )
    text = text.replace('y = { unit = "m" }\n', f"y = {{ unit = {s}, description = {s} }}\n", 1)
    text = text.replace('u = { unit = "N" }', f"u = {{ unit = {s}, description = {s} }}")
    text = text.replace('force = "k*d"', f'force = "k*d"\ndescription = {s}')
    text = text.replace(
        'y = { expr = "y", unit = "m" }', f'y = {{ expr = "y", unit = {s}, description = {s} }}'
    )
    assert text.count(s) >= 10, "every free-text field carries the payload"
    return text


def _strip_c(text: str) -> str:
    """C source without comments and with every string literal emptied (what the compiler sees as code)."""
    token = re.compile(r'"(?:\\.|[^"\\\n])*"|/\*.*?\*/', re.S)
    return token.sub(lambda m: '""' if m.group(0).startswith('"') else " ", text)


def _python_code(text: str) -> str:
    """The Python module's syntax tree with every string constant emptied (comments are not in it)."""
    tree = ast.parse(text)
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            node.value = ""
    return ast.dump(tree)


def _derive(path: Path, out: Path) -> dict[str, str]:
    """``derive`` in this process (it never executes spec text; importing the result is done apart)."""
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        assert main(["derive", str(path), "--out", str(out)]) == 0, err.getvalue()
    folder = next(p for p in out.iterdir() if p.is_dir())
    return {p.name: p.read_text(encoding="utf-8") for p in folder.iterdir() if p.is_file()}


def _import_and_call(model_py: Path, cwd: Path) -> str:
    """Import a generated model.py in a fresh interpreter (cwd = ``cwd``), evaluate rhs; its DESCRIPTION."""
    code = (
        "import importlib.util, sys, numpy\n"
        f"s = importlib.util.spec_from_file_location('m', {str(model_py)!r})\n"
        "m = importlib.util.module_from_spec(s); s.loader.exec_module(m)\n"
        "x = [0.01] * len(m.STATES); u = [0.1] * len(m.INPUTS); F = [1.0] * len(m.PORTS)\n"
        "p = [q[1] for q in m.PARAMETERS]\n"
        "r = m.rhs(x, u, F, p, numpy); y = m.outputs(x, u, F, p, numpy); m.jacobians(x, u, F, p, numpy)\n"
        "assert all(numpy.isfinite(float(v)) for v in [*r, *y]), (r, y)\n"
        "sys.stdout.write(repr(m.DESCRIPTION))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return ast.literal_eval(proc.stdout)


def _compile(folder: Path, sources: list[str], out: Path) -> str:
    """Compile ``sources`` strictly into objects; the ``nm`` listing of defined symbols."""
    symbols = []
    for src in sources:
        obj = out / (Path(src).stem + ".o")
        proc = subprocess.run(
            [CC, *STRICT, "-c", "-o", str(obj), src], cwd=folder, capture_output=True, text=True
        )
        assert proc.returncode == 0, proc.stderr
        nm = subprocess.run(
            ["nm", "--defined-only", str(obj)], capture_output=True, text=True, check=True
        )
        symbols += sorted(line.split()[-1] for line in nm.stdout.splitlines())
    return "\n".join(symbols)


# --------------------------------------------------------------------------- 1. code injection


@needs_cc
@pytest.mark.parametrize("payload", PAYLOADS, ids=range(len(PAYLOADS)))
def test_text_does_not_change_generated_code(tmp_path, payload):
    """The same spec with plain and hostile text: the same code, Python imports, C compiles, no canary."""
    plain, hostile = tmp_path / "plain", tmp_path / "hostile"
    plain.mkdir()
    hostile.mkdir()
    (plain / "spec.toml").write_text(_with_text("plain text"), encoding="utf-8")
    (hostile / "spec.toml").write_text(_with_text(payload), encoding="utf-8")
    files_plain = _derive(plain / "spec.toml", plain / "out")
    files_hostile = _derive(hostile / "spec.toml", hostile / "out")
    assert set(files_plain) == set(files_hostile)
    assert _python_code(files_plain["model.py"]) == _python_code(files_hostile["model.py"])
    for name in ("fuzzbase.c", "fuzzbase.h"):
        assert _strip_c(files_plain[name]) == _strip_c(files_hostile[name]), name
    described = _import_and_call(hostile / "out" / "fuzzbase" / "model.py", hostile)
    assert described == payload  # the text itself survives, exactly, as data
    syms = [_compile(d / "out" / "fuzzbase", ["fuzzbase.c"], d) for d in (plain, hostile)]
    assert syms[0] == syms[1] and "injected" not in syms[1]
    md = files_hostile["equations.md"]
    assert "<script>" not in md and "\n#define" not in md and "\n# ruff" not in md
    assert (
        not list(tmp_path.rglob("CANARY"))
        and not (ROOT / "CANARY").exists()
        and not Path("CANARY").exists()
    )


@needs_cc
def test_file_name_cannot_inject_code(tmp_path):
    name = 'a"""; __import__("os").system("touch CANARY"); """b ??= \\ injected.toml'
    spec = tmp_path / name
    spec.write_text(BASE, encoding="utf-8")
    files = _derive(spec, tmp_path / "out")
    _import_and_call(tmp_path / "out" / "fuzzbase" / "model.py", tmp_path)
    init = subprocess.run(
        [sys.executable, "-c", "import fuzzbase"],
        cwd=tmp_path / "out",
        env={**ENV, "PYTHONPATH": str(tmp_path / "out")},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert init.returncode == 0, init.stderr
    syms = _compile(tmp_path / "out" / "fuzzbase", ["fuzzbase.c"], tmp_path)
    assert "injected" not in syms
    assert "SPEC_FILE = " + repr(name) in files["model.py"]
    assert (
        not list(tmp_path.rglob("CANARY"))
        and not (ROOT / "CANARY").exists()
        and not Path("CANARY").exists()
    )


@needs_cc
def test_exported_c_is_not_steered_by_spec_text_or_damper_law_name(tmp_path):
    """export-c with a hostile spec and a damper law whose name carries C: same code, no symbol."""
    exported = {}
    for kind, payload in (
        ("plain", "plain"),
        ("hostile", '*/ int injected_law = 1; /*\n#define x 0 ??/ "\\'),
    ):
        folder = tmp_path / kind
        folder.mkdir()
        (folder / "spec.toml").write_text(_with_text(payload), encoding="utf-8")
        law = folder / "law.toml"
        law.write_text(
            f'[damper]\ntype = "linear"\nc = 1500.0\nname = {toml_string(payload)}\n',
            encoding="utf-8",
        )
        assert (
            main(
                [
                    "export-c",
                    "--spec",
                    str(folder / "spec.toml"),
                    "--damper",
                    str(law),
                    "--out",
                    str(folder / "c"),
                ]
            )
            == 0
        )
        exported[kind] = {p.name: _strip_c(p.read_text()) for p in (folder / "c").glob("*.[ch]")}
        syms = _compile(folder / "c", ["fuzzbase.c", "fuzzbase_sim.c", "example.c"], folder)
        assert "injected" not in syms
        text = (folder / "c" / "fuzzbase_sim.h").read_text()
        assert "\n#define x 0" not in text
    assert exported["plain"] == exported["hostile"]


def test_escapers_neutralise_every_terminator():
    text = 'a */ b /* c ??/ d \\\n#e """ f \u2028 g \x00 h ` | $ <i>'
    c = c_comment(text)
    assert "*/" not in c and "/*" not in c and "??" not in c and "\\" not in c and "\n" not in c
    assert "\x00" not in c and "\u2028" not in c
    p = py_comment(text)
    assert "\n" not in p and "\u2028" not in p and "\x00" not in p and "\r" not in p
    assert c_string('"??=\\') == '"\\042\\077\\077=\\134"'
    m = md_text(text)
    assert "<i>" not in m and "\n" not in m and "\\|" in m and "\\$" in m


# ------------------------------------------------------------------------------ 2. identifiers


BAD_NAMES = {
    "entry": "C keyword",
    "int": "C keyword",
    "default": "C keyword",
    "lambda": "Python keyword",
    "None": "Python keyword",
    "fn": "generated Python uses",
    "exp": "C keyword or a name the generated C",
    "M_PI": "generated C uses",
    "NAMES": "reserved",
    "Default": "reserved",
    "a__b": "double underscores",
    "_x": "ASCII letters",
    "_c0": "ASCII letters",
    "x" * 25: "at most 24",
    "\u00e9t\u00e9": "ASCII letters",
    "a-b": "ASCII letters",
    "a\nb": "ASCII letters",
    "1a": "ASCII letters",
}


@pytest.mark.parametrize(
    ("name", "reason"), BAD_NAMES.items(), ids=[repr(n)[:20] for n in BAD_NAMES]
)
def test_bad_parameter_name_is_refused_with_key_line_and_reason(tmp_path, name, reason):
    key = toml_string(name)
    text = BASE.replace(
        'k = { value = 100.0, unit = "N/m" }', f'{key} = {{ value = 100.0, unit = "N/m" }}'
    )
    text = text.replace('force = "k*d"', 'force = "100*d"')
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SpecError) as info:
        load_spec(path)
    message = str(info.value)
    assert message.startswith(f"{path}:"), message
    assert f"[parameters.{printable(name)}]" in message and reason in message, message
    if len(name) <= 24:  # derived names (F_<element>, <coordinate>_dot) may be longer
        with pytest.raises(ValueError):
            identifier(name)


def test_one_rule_accepts_every_shipped_name():
    for spec_path in shipped_specs():
        spec = load_spec(spec_path)
        for n in [*spec.symbols, *(o.name for o in spec.outputs)]:
            assert name_problem(n) is None, (spec_path, n)


def test_port_force_name_clash_is_refused(tmp_path):
    text = BASE.replace(
        'c = { value = 3.0, unit = "N s/m" }', 'F_damper = { value = 3.0, unit = "N s/m" }'
    )
    (tmp_path / "clash.toml").write_text(text)
    with pytest.raises(
        SpecError, match=r"\[elements.damper\].*'F_damper', which is already a parameter"
    ):
        load_spec(tmp_path / "clash.toml")


def test_output_names_differing_in_case_are_refused(tmp_path):
    text = BASE.replace(
        'y = { expr = "y", unit = "m" }', 'y = { expr = "y", unit = "m" }\nY = "y_dot"'
    )
    (tmp_path / "case.toml").write_text(text)
    with pytest.raises(SpecError, match=r"\[outputs.Y\].*only in case"):
        load_spec(tmp_path / "case.toml")


# ------------------------------------------------------------------------ 3. portable constants


def _generated_python_imports(model_py: Path) -> None:
    _import_and_call(model_py, model_py.parent)


@needs_cc
@pytest.mark.parametrize(
    "spec", [*(p.stem for p in shipped_specs()), "constants", "injection_description", "nonsmooth"]
)
def test_generated_code_compiles_strict_and_imports(tmp_path, spec):
    if spec in {p.stem for p in shipped_specs()}:
        folder = GENERATED / spec
    else:
        _derive(CORPUS / f"{spec}.toml", tmp_path / "out")
        folder = next((tmp_path / "out").iterdir())
    c_text = (folder / f"{folder.name}.c").read_text() + (folder / f"{folder.name}.h").read_text()
    assert not re.search(r"\bM_(PI|E)\b", c_text)
    _compile(folder, [f"{folder.name}.c"], tmp_path)
    _generated_python_imports(folder / "model.py")


def test_constants_print_as_literals(tmp_path):
    gen = generate(CORPUS / "constants.toml")
    c = gen.files["constants/constants.c"]
    py = gen.files["constants/model.py"]
    assert "3.141592653589793" in c and "2.718281828459045" in c
    assert "2.718281828459045" in py and not re.search(r"\be\b", _strip_c(py).replace("fn.", ""))


# ----------------------------------------------------------------------------- 4. limits


def _spec_with(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new, 1)


LIMIT_CASES = {
    "nan-force": (
        _spec_with('force = "k*d"', "force = nan"),
        "elements.spring.force",
        "finite number",
    ),
    "inf-force": (
        _spec_with('force = "u"', "force = -inf"),
        "elements.drive.force",
        "finite number",
    ),
    "inf-value": (
        _spec_with("value = 100.0", "value = inf"),
        "parameters.k.value",
        "finite number",
    ),
    "inf-bound": (
        _spec_with(
            'k = { value = 100.0, unit = "N/m" }', "k = { value = 100.0, bounds = [0.0, inf] }"
        ),
        "parameters.k.bounds",
        "finite number",
    ),
    "inf-gravity": (BASE + "\n[gravity]\ng = inf\n", "gravity.g", "finite number"),
    "exponent-2^6": (
        _spec_with('force = "k*d"', 'force = "k*d^(2^6)"'),
        "elements.spring.force",
        "too large",
    ),
    "power-of-power": (
        _spec_with('force = "k*d"', 'force = "k*d*(10**64)**64"'),
        "elements.spring.force",
        "too large",
    ),
    "integer-power": (
        _spec_with('force = "k*d"', 'force = "k*d*(10^15)^4"'),
        "elements.spring.force",
        "larger than 2^53",
    ),
    "exp-overflow": (
        _spec_with('force = "k*d"', 'force = "exp(1000)*m*d"'),
        "elements.spring.force",
        "not a finite number",
    ),
    "huge-integer": (
        _spec_with('force = "k*d"', 'force = "99999999999999999999*d"'),
        "elements.spring.force",
        "too large",
    ),
    "division-by-zero": (
        _spec_with('force = "k*d"', 'force = "k*d/0"'),
        "elements.spring.force",
        "division by zero",
    ),
    "nested-100": (
        _spec_with('force = "k*d"', 'force = "' + "(" * 100 + "k*d" + ")" * 100 + '"'),
        "elements.spring.force",
        "nested",
    ),
    "nested-10000": (
        _spec_with('force = "k*d"', 'force = "' + "(" * 10000 + "k*d" + ")" * 10000 + '"'),
        "elements.spring.force",
        "characters",
    ),
    "chain-1000": (
        _spec_with('force = "k*d"', 'force = "' + "+".join(["d"] * 900) + '"'),
        "elements.spring.force",
        "nested more than",
    ),
    "unary-1000": (
        _spec_with('force = "k*d"', 'force = "' + "-" * 1000 + 'd"'),
        "elements.spring.force",
        "nested more than",
    ),
    # without gravity these are free coordinates (issue 11); under gravity, floating bodies
    "no-elements": (
        re.sub(r"\[elements\..*?(?=\[outputs\])", "[gravity]\ng = 9.81\n\n", BASE, flags=re.S),
        "coordinates.y",
        "coordinate 'y' is held by nothing",
    ),
    "springless": (
        _spec_with(
            'type = "spring"\ntop = "ground"\nbottom = "y"\nforce = "k*d"',
            'type = "spring"\ntop = "ground"\nbottom = "y"\nforce = "k*v"',
        ).replace("[elements.spring]", "[gravity]\ng = 9.81\n\n[elements.spring]"),
        "coordinates.y",
        "coordinate 'y' is held by nothing",
    ),
    "two-coordinates-one-body": (
        _spec_with('y = { unit = "m" }\n', 'y = { unit = "m" }\ny2 = { unit = "m" }\n').replace(
            'z = "y"', 'z = "y + y2"'
        ),
        "coordinates.y",
        "'y', 'y2' are not independent",
    ),
    "coordinate-without-mass": (
        _spec_with('y = { unit = "m" }\n', 'y = { unit = "m" }\nq = { unit = "m" }\n'),
        "coordinates.q",
        "appears in no kinetic energy term",
    ),
}


@pytest.mark.parametrize(("text", "key", "expected"), LIMIT_CASES.values(), ids=LIMIT_CASES.keys())
def test_limits_give_a_located_error_quickly(tmp_path, capsys, text, key, expected):
    path = tmp_path / "limit.toml"
    path.write_text(text)
    start = time.perf_counter()
    code = main(["derive", str(path), "--out", str(tmp_path / "out")])
    elapsed = time.perf_counter() - start
    err = capsys.readouterr().err
    assert code == 2, err
    assert elapsed < 10, elapsed
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.match(rf"error: {re.escape(str(path))}:\d+: \[{re.escape(key)}\]", lines[0]), lines[0]
    assert expected in lines[0], lines[0]
    assert not (tmp_path / "out").exists()
