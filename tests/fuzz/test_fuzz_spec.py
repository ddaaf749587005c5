"""Fuzzing the spec -> derive -> generated code pipeline with hypothesis (issue 16).

Each case mutates the corpus base spec (free text with injection payloads, identifiers drawn from
keywords and random strings, random expressions, non-finite and huge numbers, hostile file names)
and runs ``derive`` on it.  Properties, for every case:

- ``derive`` exits 0 or 2; on 2 it prints one line ``error: ...`` (a SpecError), never a traceback;
- it finishes within ``CASE_SECONDS`` (SIGALRM), so no case hangs;
- no canary file appears (payloads try ``touch CANARY``) and nothing is written outside the
  case's own folder (the repository's ``generated/`` is unchanged);
- when it derives, the generated ``model.py`` imports and evaluates, and the C compiles with
  ``gcc -std=c99 -Wall -Wextra -Werror -pedantic``; every fifth derived case is also exported with
  ``export-c`` (with the case's text as the damper law name) and compiled.

Quick by default (the whole file well under 60 s); ``HALFCAR_FUZZ_LONG=1`` runs ``LONG_CASES``
cases (``HALFCAR_FUZZ_CASES=n`` to change) and ``HALFCAR_FUZZ_REPORT=path.json`` writes the counts (docs/security.md).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import json
import keyword
import os
import shutil
import signal
import subprocess
import tempfile
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from halfcar_opt.cli import main
from tests.fuzz.hostile import CORPUS, PAYLOADS, toml_string

ROOT = Path(__file__).resolve().parents[2]
CC = shutil.which("gcc") or shutil.which("cc")
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
LONG = os.environ.get("HALFCAR_FUZZ_LONG") == "1"
LONG_CASES = int(os.environ.get("HALFCAR_FUZZ_CASES", "2200"))
QUICK_CASES = 80
CASE_SECONDS = 30
BASE = (CORPUS / "base.toml").read_text()
COUNTS: Counter[str] = Counter()

pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler on PATH")


class CaseTimeout(Exception):
    """A case ran past CASE_SECONDS: the derivation hangs."""


@contextlib.contextmanager
def time_limit(seconds: int):
    """Raise CaseTimeout in the main thread after ``seconds``."""

    def on_alarm(signum, frame):
        raise CaseTimeout(f"case ran past {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file() and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(folder)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------- strategies

KEYWORDS = sorted(
    {
        *keyword.kwlist,
        "entry",
        "int",
        "double",
        "default",
        "NAMES",
        "fn",
        "main",
        "exp",
        "pi",
        "_x",
        "_c0",
        "_p",
        "e",
        "E",
        "M_PI",
        "NAN",
        "sin",
        "ground",
        "d",
        "v",
        "t",
        "y_dot",
        "F_damper",
    }
)
identifiers = st.one_of(
    st.sampled_from(KEYWORDS),
    st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,30}", fullmatch=True),
    st.text(min_size=1, max_size=12),
)
payload_text = st.one_of(
    st.sampled_from(PAYLOADS),
    st.lists(
        st.sampled_from(
            [
                *PAYLOADS,
                "*/",
                "/*",
                '"""',
                "'''",
                "\\",
                "\n",
                "??/",
                "\x00",
                "\u2028",
                "#define X 1",
                "`",
                "|",
                "$",
            ]
        ),
        max_size=6,
    ).map("".join),
    st.text(max_size=40),
)
numbers = st.one_of(
    st.sampled_from(
        [
            "nan",
            "inf",
            "-inf",
            "1e308",
            "-1e308",
            "1e-320",
            "0",
            "-0.0",
            "99999999999999999999",
            "9007199254740993",
            "0x10",
            "1e999",
        ]
    ),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
)
atoms = st.one_of(
    st.sampled_from(
        [
            "k",
            "m",
            "c",
            "d",
            "v",
            "u",
            "y",
            "pi",
            "exp(1)",
            "q",
            "__import__",
            "k.real",
            "1e308",
            "10**64",
            "2^6",
            "0",
            "1/0",
        ]
    ),
    st.integers(min_value=-(10**20), max_value=10**20).map(str),
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(repr),
)


def _combine(children: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
    binary = st.tuples(
        children, st.sampled_from(["+", "-", "*", "/", "^", "**", "%", "<", "and"]), children
    )
    call = st.tuples(
        st.sampled_from(
            [
                "sin",
                "cos",
                "exp",
                "log",
                "sqrt",
                "abs",
                "tanh",
                "sign",
                "atan",
                "eval",
                "max",
                "min",
            ]
        ),
        children,
    )
    return st.one_of(
        binary.map(lambda t: f"{t[0]}{t[1]}{t[2]}"),
        call.map(lambda t: f"{t[0]}({t[1]})"),
        children.map(lambda c: f"({c})"),
        children.map(lambda c: f"-{c}"),
    )


expressions = st.one_of(
    st.recursive(atoms, _combine, max_leaves=30),
    st.tuples(st.sampled_from(["(", "-", "sin("]), st.integers(50, 3000)).map(
        lambda t: t[0] * t[1] + "d" + (")" * t[1] if t[0] != "-" else "")
    ),
    st.integers(50, 2000).map(lambda n: "+".join(["d"] * n)),
)

TEXT_FIELDS = [
    'description = "Base of the hostile corpus: a 1-DOF mass on a spring, a damper port and a force input."',
    'm = { value = 2.0, unit = "kg" }',
    'y = { unit = "m" }\n',
    'u = { unit = "N" }',
    'y = { expr = "y", unit = "m" }',
]
NAMES = [
    ("k = { value", "k*d", "k"),
    ("y = { unit", None, "y"),
    ("[elements.damper]", None, "damper"),
    ("[outputs]\ny = {", None, "y_out"),
    ("u = { unit", 'force = "u"', "u"),
]
EXPR_FIELDS = ['force = "k*d"', 'mass = "m"', 'force = "u"', 'expr = "y"', 'z = "y"']
NUMBER_FIELDS = ["value = 2.0", "value = 100.0", "value = 3.0"]


@st.composite
def mutated_spec(draw) -> tuple[str, str, str]:
    """(kind, file name, spec text) of one mutation of the base spec."""
    kind = draw(st.sampled_from(["text", "name", "expression", "number", "file_name", "combo"]))
    text, file_name, payload = BASE, "spec.toml", draw(payload_text)
    if kind in ("text", "combo"):
        field = draw(st.sampled_from(TEXT_FIELDS))
        if field.startswith("description"):
            text = text.replace(
                field, f"description = {toml_string(payload)}\nnotes = {toml_string(payload)}"
            )
        elif field.startswith("y = { expr"):
            text = text.replace(
                field,
                f'y = {{ expr = "y", unit = {toml_string(payload)}, '
                f"description = {toml_string(payload)} }}",
            )
        else:
            head = field.rstrip("\n")[:-1].rstrip()
            text = text.replace(
                field.rstrip("\n"), f"{head}, description = {toml_string(payload)} }}", 1
            )
    if kind in ("name", "combo"):
        new = draw(identifiers)
        key = toml_string(new)
        which = draw(st.sampled_from(["parameter", "coordinate", "element", "output"]))
        if which == "parameter":
            text = text.replace("k = { value", f"{key} = {{ value", 1).replace(
                'force = "k*d"', 'force = "100*d"'
            )
        elif which == "coordinate":
            text = text.replace('y = { unit = "m" }\n', f'{key} = {{ unit = "m" }}\n', 1)
        elif which == "element":
            text = text.replace("[elements.damper]", f"[elements.{key}]")
        else:
            text = text.replace("[outputs]\ny = {", f"[outputs]\n{key} = {{")
    if kind in ("expression", "combo"):
        field = draw(st.sampled_from(EXPR_FIELDS))
        key = field.split(" = ")[0]
        text = text.replace(field, f"{key} = {toml_string(draw(expressions))}", 1)
    if kind == "number":
        field = draw(st.sampled_from([*NUMBER_FIELDS, 'force = "k*d"', "[gravity]"]))
        value = draw(numbers)
        if field == "[gravity]":
            text += f"\n[gravity]\ng = {value}\n"
        elif field.startswith("force"):
            text = text.replace(field, f"force = {value}", 1)
        else:
            text = text.replace(field, f"value = {value}", 1)
    if kind in ("file_name", "combo"):
        stem = "".join(ch for ch in payload if ch not in "/\x00")[:60] or "empty"
        file_name = f"{stem}.toml"
    return kind, file_name, text


# ------------------------------------------------------------------------------- one case


def _import_model(model_py: Path) -> None:
    spec = importlib.util.spec_from_file_location(f"fuzz_model_{abs(hash(model_py))}", model_py)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    x = np.full(len(module.STATES), 0.01)
    u, f = np.full(len(module.INPUTS), 0.1), np.full(len(module.PORTS), 1.0)
    p = np.array([q[1] for q in module.PARAMETERS], dtype=float)
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        module.rhs(x, u, f, p, np)
        module.outputs(x, u, f, p, np)
        module.jacobians(x, u, f, p, np)
        module.static_residual(x[: len(module.COORDINATES)], p, np)


def _compile(folder: Path, sources: list[str]) -> None:
    for src in sources:
        proc = subprocess.run(
            [CC, *STRICT, "-c", "-o", os.devnull, src], cwd=folder, capture_output=True, text=True
        )
        if proc.returncode != 0:
            COUNTS["compile_failures"] += 1
            raise AssertionError(f"{folder / src} does not compile:\n{proc.stderr}")


def _cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


def run_case(workdir: Path, file_name: str, text: str, payload_name: str, export: bool) -> str:
    """Derive one spec in its own folder and check every property; 'derived' or 'refused'."""
    case = Path(tempfile.mkdtemp(dir=workdir))
    spec = case / file_name
    spec.write_text(text, encoding="utf-8", errors="surrogatepass")
    out = case / "out"
    cwd = Path.cwd()
    os.chdir(case)
    try:
        with time_limit(CASE_SECONDS):
            try:
                code, err = _cli(["derive", str(spec), "--out", str(out)])
            except CaseTimeout:
                COUNTS["hangs"] += 1
                raise
            except BaseException:
                COUNTS["tracebacks"] += 1
                raise
            if code == 2:
                lines = err.strip().splitlines()
                if len(lines) != 1 or not lines[0].startswith("error: "):
                    COUNTS["tracebacks"] += 1
                    raise AssertionError(f"not a one-line error:\n{err}")
                assert not out.exists() or not any(out.rglob("*.py")), "a refused spec wrote files"
                result = "refused"
            else:
                assert code == 0, (code, err)
                folder = next(p for p in out.iterdir() if p.is_dir())
                try:
                    _import_model(folder / "model.py")
                except Exception:
                    COUNTS["import_failures"] += 1
                    raise
                _compile(folder, [f"{folder.name}.c"])
                if export:
                    law = case / "law.toml"
                    law.write_text(
                        f'[damper]\ntype = "linear"\nc = 1500.0\nname = {toml_string(payload_name)}\n',
                        encoding="utf-8",
                        errors="surrogatepass",
                    )
                    code, err = _cli(
                        [
                            "export-c",
                            "--spec",
                            str(spec),
                            "--damper",
                            str(law),
                            "--out",
                            str(case / "c"),
                        ]
                    )
                    assert code == 0, err
                    _compile(case / "c", [f"{folder.name}_sim.c", "example.c"])
                    COUNTS["exported"] += 1
                result = "derived"
    finally:
        os.chdir(cwd)
    canaries = [p for p in (case, cwd, ROOT, workdir) if (p / "CANARY").exists()]
    if canaries:
        COUNTS["canaries"] += 1
        raise AssertionError(f"canary file in {canaries}")
    unexpected = [
        p.name for p in case.iterdir() if p.name not in {file_name, "out", "law.toml", "c"}
    ]
    if unexpected:
        COUNTS["writes_outside"] += 1
        raise AssertionError(f"unexpected files {unexpected}")
    shutil.rmtree(case)
    return result


# ------------------------------------------------------------------------------- the tests


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A folder for the cases; the repository's generated/ must be unchanged after all of them."""
    before = _tree_digest(ROOT / "generated")
    folder = tmp_path_factory.mktemp("fuzz")
    yield folder
    assert _tree_digest(ROOT / "generated") == before, "a fuzz case wrote into generated/"
    report = os.environ.get("HALFCAR_FUZZ_REPORT")
    if report:
        Path(report).write_text(json.dumps(dict(sorted(COUNTS.items())), indent=2) + "\n")


@pytest.mark.parametrize("path", sorted(CORPUS.glob("*.toml")), ids=lambda p: p.stem)
def test_corpus_spec_is_refused_cleanly_or_compiles(workdir, path):
    COUNTS["cases"] += 1
    COUNTS[
        run_case(workdir, path.name, path.read_text(encoding="utf-8"), "corpus", export=True)
    ] += 1


@settings(
    max_examples=LONG_CASES if LONG else QUICK_CASES,
    deadline=None,
    database=None,
    derandomize=not LONG,
    suppress_health_check=list(HealthCheck),
)
@given(case=mutated_spec())
def test_mutated_spec_is_refused_cleanly_or_compiles(workdir, case):
    kind, file_name, text = case
    COUNTS["cases"] += 1
    COUNTS[f"kind_{kind}"] += 1
    result = run_case(workdir, file_name, text, file_name, export=COUNTS["cases"] % 5 == 0)
    COUNTS[result] += 1
