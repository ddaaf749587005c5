"""Malformed specs: each is refused with a SpecError naming file, key, line and what was expected,
the command line exits 2 with one line and no traceback, and nothing in a spec is ever executed."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from derive.errors import SpecError
from derive.spec import load_spec
from halfcar_opt.cli import main

ROOT = Path(__file__).resolve().parents[1]

GOOD = """\
[model]
name = "tiny"

[parameters]
M = { value = 400.0, unit = "kg" }
M_w = { value = 40.0, unit = "kg" }
k = { value = 50000.0, unit = "N/m" }
k_t = { value = 200000.0, unit = "N/m" }
g = { value = 9.81, unit = "m/s^2" }

[coordinates]
y_b = { unit = "m" }
y_w = { unit = "m" }

[inputs]
road = { unit = "m" }

[bodies.body]
mass = "M"
z = "y_b"

[bodies.wheel]
mass = "M_w"
z = "y_w"

[gravity]
g = "g"

[elements.spring]
type = "spring"
top = "y_b"
bottom = "y_w"
force = "k*d"

[elements.damper]
type = "damper"
top = "y_b"
bottom = "y_w"
port = true

[elements.tyre]
type = "tyre"
top = "y_w"
bottom = "road"
force = "k_t*d"

[outputs]
body_acc = { expr = "y_b_ddot", unit = "m/s^2" }
"""


def _mutate(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


def _line(text: str, fragment: str) -> int:
    """1-based line of the first line containing ``fragment``."""
    return next(i + 1 for i, line in enumerate(text.splitlines()) if fragment in line)


# (id, spec text, key named in the message, line fragment, phrase saying what was expected)
CASES = [
    (
        "unknown-symbol",
        _mutate('force = "k*d"', 'force = "k*d + q*d"'),
        "elements.spring.force",
        'force = "k*d + q*d"',
        "unknown symbol 'q'",
    ),
    (
        "undefined-parameter",
        _mutate('mass = "M_w"', 'mass = "M_wheel"'),
        "bodies.wheel.mass",
        'mass = "M_wheel"',
        "unknown symbol 'M_wheel'",
    ),
    (
        "missing-value",
        _mutate('M_w = { value = 40.0, unit = "kg" }', 'M_w = { unit = "kg" }'),
        "parameters.M_w",
        "M_w = { unit",
        "missing 'value'",
    ),
    (
        "non-numeric-value",
        _mutate("value = 40.0,", 'value = "forty",'),
        "parameters.M_w.value",
        "M_w = {",
        "expected a finite number",
    ),
    (
        "non-positive-mass",
        _mutate("M = { value = 400.0", "M = { value = -400.0"),
        "bodies.body.mass",
        'mass = "M"',
        "mass must be positive",
    ),
    (
        "zero-mass",
        _mutate("M_w = { value = 40.0", "M_w = { value = 0.0"),
        "bodies.wheel.mass",
        'mass = "M_w"',
        "mass must be positive",
    ),
    (
        "duplicate-parameter-coordinate",
        _mutate(
            'g = { value = 9.81, unit = "m/s^2" }',
            'g = { value = 9.81, unit = "m/s^2" }\ny_b = { value = 1.0 }',
        ),
        "coordinates.y_b",
        "y_b = { unit",
        "duplicate name 'y_b': already used as a parameter",
    ),
    (
        "coordinate-without-energy",
        _mutate('y_w = { unit = "m" }', 'y_w = { unit = "m" }\ny_x = { unit = "m" }'),
        "coordinates.y_x",
        "y_x = {",
        "appears in no kinetic energy term",
    ),
    (
        "damper-unknown-points",
        _mutate(
            'top = "y_b"\nbottom = "y_w"\nport = true',
            'top = "chassis"\nbottom = "y_w"\nport = true',
        ),
        "elements.damper.top",
        'top = "chassis"',
        "unknown point 'chassis': expected one of",
    ),
    (
        "unknown-element-type",
        _mutate('type = "spring"', 'type = "sprung"'),
        "elements.spring.type",
        'type = "sprung"',
        "expected one of spring, damper, tyre, force",
    ),
    (
        "unknown-key",
        _mutate('mass = "M"', 'mass = "M"\ninertia = "M"'),
        "bodies.body.inertia",
        'inertia = "M"',
        "unknown key 'inertia'",
    ),
    (
        "tyre-on-a-body",
        _mutate('bottom = "road"', 'bottom = "y_b"'),
        "elements.tyre.bottom",
        'bottom = "y_b"',
        "a tyre's bottom must be a road input",
    ),
    (
        "bad-output",
        _mutate('expr = "y_b_ddot"', 'expr = "y_q_ddot"'),
        "outputs.body_acc.expr",
        "body_acc = {",
        "unknown symbol 'y_q_ddot'",
    ),
    (
        "reserved-name",
        _mutate("k = { value", "sin = { value"),
        "parameters.sin",
        "sin = {",
        "reserved",
    ),
    (
        "complex-mass",
        _mutate('mass = "M"', 'mass = "sqrt(0-M)"'),
        "bodies.body.mass",
        'mass = "sqrt(0-M)"',
        "must be a finite real number",
    ),
    (
        "infinite-mass",
        _mutate('mass = "M"', 'mass = "M/0"'),
        "bodies.body.mass",
        'mass = "M/0"',
        "must be a finite real number",
    ),
    (
        "infinite-constant",
        _mutate('force = "k*d"', 'force = "k*d + 1e999*d"'),
        "elements.spring.force",
        'force = "k*d + 1e999*d"',
        "not a finite number",
    ),
    (
        "huge-exponent",
        _mutate('force = "k*d"', 'force = "k*d + k*d^(9^9^9)"'),
        "elements.spring.force",
        'force = "k*d + k*d^(9^9^9)"',
        "too large",
    ),
    (
        "nan-value",
        _mutate("M = { value = 400.0", "M = { value = nan"),
        "parameters.M.value",
        "M = { value = nan",
        "expected a finite number",
    ),
    (
        "names-differ-in-case",
        _mutate(
            'g = { value = 9.81, unit = "m/s^2" }',
            'g = { value = 9.81, unit = "m/s^2" }\nm = { value = 1.0 }',
        ),
        "parameters.m",
        "m = { value = 1.0 }",
        "differs from the parameter 'M' only in case",
    ),
]


@pytest.mark.parametrize(
    ("text", "key", "fragment", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_spec_message_names_file_key_line_and_expectation(
    tmp_path, text, key, fragment, expected
):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        load_spec(path)
    message = str(info.value)
    line = _line(text, fragment)
    assert message.startswith(f"{path}:{line}: [{key}]"), message
    assert expected in message, message


@pytest.mark.parametrize(
    ("text", "line_no"),
    [
        (
            _mutate(
                'k = { value = 50000.0, unit = "N/m" }', 'k = { value = 50000.0, unit = "N/m" '
            ),
            7,
        ),
        (_mutate('force = "k*d"', 'force = "k*d'), _line(GOOD, 'force = "k*d"')),
        (_mutate("[bodies.body]", "[bodies.body"), _line(GOOD, "[bodies.body]")),
    ],
    ids=["unclosed-inline-table", "unclosed-string", "unclosed-header"],
)
def test_toml_syntax_error_gives_file_and_line(tmp_path, text, line_no):
    path = tmp_path / "broken.toml"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        load_spec(path)
    message = str(info.value)
    assert message.startswith(f"{path}: TOML syntax error")
    assert re.search(rf"line {line_no}\b", message), message


INJECTIONS = [
    "__import__('os').system('touch {marker}')",
    "k.__class__",
    "(lambda: __import__('os').system('touch {marker}'))()",
    "k[0]",
    "__builtins__",
    "eval('1')",
    "open('{marker}', 'w')",
    "[k for k in ()]",
    "k if d else d",
    "sin(d, k=1)",
    "'text'",
    "d < k",
]


@pytest.mark.parametrize("attack", INJECTIONS)
def test_injection_is_refused_and_runs_nothing(tmp_path, attack):
    marker = tmp_path / "pwned"
    expr = attack.format(marker=marker).replace('"', "'")
    path = tmp_path / "evil.toml"
    path.write_text(_mutate('force = "k*d"', f'force = "{expr}"'))
    with pytest.raises(SpecError) as info:
        load_spec(path)
    message = str(info.value)
    assert message.startswith(
        f"{path}:{_line(path.read_text(), 'force = ')}: [elements.spring.force]"
    ), message
    assert "allowed" in message or "unknown symbol" in message, message
    assert not marker.exists()


@pytest.mark.parametrize("place", ['mass = "M"', 'z = "y_b"', 'expr = "y_b_ddot"'])
def test_injection_refused_in_every_expression_field(tmp_path, place):
    marker = tmp_path / "pwned"
    key, _, _ = place.partition(" = ")
    path = tmp_path / "evil.toml"
    path.write_text(_mutate(place, f"{key} = \"__import__('os').system('touch {marker}')\""))
    with pytest.raises(SpecError, match="is not allowed"):
        load_spec(path)
    assert not marker.exists()


@pytest.mark.parametrize(
    ("text", "expected"), [(c[1], c[4]) for c in CASES[:9]], ids=[c[0] for c in CASES[:9]]
)
def test_cli_exits_2_with_one_line(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code = main(["derive", str(path), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"error: {path}:") and expected in lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "out").exists()


def test_cli_unknown_spec_name_exits_2(capsys):
    assert main(["derive", "no_such_model", "--check"]) == 2
    err = capsys.readouterr().err
    assert "unknown spec 'no_such_model'" in err and "halfcar" in err


def test_cli_subprocess_refuses_injection_without_traceback(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.toml"
    path.write_text(
        _mutate('force = "k*d"', f"force = \"__import__('os').system('touch {marker}')\"")
    )
    proc = subprocess.run(
        [sys.executable, "-m", "halfcar_opt", "derive", str(path), "--out", str(tmp_path / "out")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "[elements.spring.force]" in proc.stderr and "is not allowed" in proc.stderr
    assert not marker.exists()
    assert not (tmp_path / "out").exists()


def test_good_spec_is_accepted(tmp_path):
    """The base of the mutations above is itself valid (so each failure is the mutation's)."""
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    spec = load_spec(path)
    assert [c.name for c in spec.coordinates] == ["y_b", "y_w"]
    assert [e.name for e in spec.ports] == ["damper"]
