"""``export-c``: the exported C99 builds warning-free and sanitizer-clean, its example program gives
the Python ``rk4`` path's numbers to 1e-9, its damper law is the Python law's, bad input exits 2."""

from __future__ import annotations

import argparse
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from derive.generate import generate
from halfcar_opt.commands import export_c as export_command
from halfcar_opt.engine import damper_c
from halfcar_opt.engine.dampers import (
    DamperLaw,
    LinearDamper,
    PolynomialDamper,
    TableDamper,
    load_law,
)
from halfcar_opt.engine.excitation import RoadExcitation, SampledExcitation
from halfcar_opt.engine.integrators import Simulator
from halfcar_opt.engine.model import load_model
from halfcar_opt.engine.roads import BumpRoad
from halfcar_opt.engine.system import ClosedLoop
from halfcar_opt.errors import UserError
from halfcar_opt.export_c import export_c

CC = shutil.which("cc") or shutil.which("gcc")
needs_cc = pytest.mark.skipif(
    CC is None, reason="no C compiler (cc or gcc) on PATH: cannot build the exported C"
)
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
SANITIZE = [
    "-std=c99",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-pedantic",
    "-O1",
    "-g",
    "-fno-omit-frame-pointer",
    "-fsanitize=address,undefined",
    "-fno-sanitize-recover=all",
]
RTOL = 1e-9


def build(folder: Path, prefix: str, flags: list[str], name: str) -> Path:
    """Compile the example program with ``flags``; fails the test with the compiler's messages."""
    exe = folder / name
    cmd = [CC, *flags, "-o", str(exe), "example.c", f"{prefix}_sim.c", f"{prefix}.c", "-lm"]
    result = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    return exe


def run_example(exe: Path, *args: object) -> subprocess.CompletedProcess:
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=60)


def write_inputs(path: Path, t: np.ndarray, signals: dict[str, np.ndarray]) -> None:
    pd.DataFrame({"t": t, **signals}).to_csv(path, index=False, float_format="%.17g")


def python_rk4(
    spec: str | Path,
    law: DamperLaw,
    t: np.ndarray,
    signals: dict[str, np.ndarray],
    grid: np.ndarray | None = None,
) -> pd.DataFrame:
    """The reference: Python's fixed-step RK4 (CasADi virtual machine) on the sampled inputs."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = load_model(spec)
        sim = Simulator(
            ClosedLoop(model, law),
            SampledExcitation(model, t, signals),
            t if grid is None else grid,
            "rk4",
            compile_c=False,
        )
        return sim.run(check_range=False).frame()


def assert_same_channels(c_csv: Path, ref: pd.DataFrame) -> None:
    """Every channel equal to 1e-9 relative (absolute floor 1e-12 of the channel's peak for zero crossings)."""
    out = pd.read_csv(c_csv)
    assert list(out.columns) == list(ref.columns)
    assert len(out) == len(ref)
    for name in ref.columns:
        want, got = ref[name].to_numpy(), out[name].to_numpy()
        peak = float(np.max(np.abs(want)))
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=1e-12 * peak, err_msg=name)


@pytest.fixture(scope="module")
def halfcar(tmp_path_factory):
    """The half-car with the paper damper exported, built strict, and a bump input that drives the
    deflection velocity past the law's valid range (0.05 m high, 0.5 m wide at 5 m/s)."""
    folder = tmp_path_factory.mktemp("halfcar_c")
    export = export_c("halfcar", "paper", folder)
    model = load_model("halfcar")
    t = np.round(np.arange(0.0, 3.0 + 5e-4, 1e-3), 12)
    u = RoadExcitation(model, BumpRoad(0.05, 0.5, 5.0)).values(t, 5.0, model.param_defaults)
    signals = {n: u[i] for i, n in enumerate(model.inputs)}
    write_inputs(folder / "in.csv", t, signals)
    return {"dir": folder, "export": export, "t": t, "signals": signals, "law": load_law("paper")}


@needs_cc
def test_make_builds_strict_and_matches_python_rk4(halfcar):
    folder = halfcar["dir"]
    make = subprocess.run(
        ["make", "-B", f"CFLAGS={' '.join(STRICT)}"], cwd=folder, capture_output=True, text=True
    )
    assert make.returncode == 0, make.stdout + make.stderr
    result = run_example(folder / "example", folder / "in.csv", folder / "out.csv")
    assert result.returncode == 0, result.stderr
    # the bump is sharp enough to leave the paper law's range: the C says so, like Python
    assert (
        "damper law 'paper'" in result.stderr
        and "outside its valid range [-0.68, 0.68]" in result.stderr
    )
    assert_same_channels(
        folder / "out.csv", python_rk4("halfcar", halfcar["law"], halfcar["t"], halfcar["signals"])
    )


@needs_cc
def test_fixed_step_dt_interpolates_like_python(halfcar):
    folder, t = halfcar["dir"], halfcar["t"]
    exe = build(folder, "halfcar", STRICT, "example_strict")
    dt = 0.0025  # 2.5 sample intervals: stage inputs fall between samples
    result = run_example(exe, folder / "in.csv", folder / "out_dt.csv", dt)
    assert result.returncode == 0, result.stderr
    n = 0
    while t[0] + (n + 1) * dt <= t[-1] + 1e-9 * dt:
        n += 1
    grid = t[0] + np.arange(n + 1) * dt
    ref = python_rk4("halfcar", halfcar["law"], t, halfcar["signals"], grid)
    assert_same_channels(folder / "out_dt.csv", ref)


BAD_INPUTS = {
    "missing_column.csv": ("t,road_front\n0,0\n1,0\n", "no column 'road_rear'"),
    "short_row.csv": ("t,road_front,road_rear\n0,0,0\n0.001,0\n", "line 3: 2 field(s), expected 3"),
    "text.csv": (
        "t,road_front,road_rear\n0,0,0\n0.001,abc,0\n",
        "column 2 ('road_front'): expected a finite number",
    ),
    "nan.csv": (
        "t,road_front,road_rear\n0,0,0\n0.001,nan,0\n",
        "expected a finite number, got 'nan'",
    ),
    "time_back.csv": (
        "t,road_front,road_rear\n0,0,0\n0.002,0,0\n0.001,0,0\n",
        "line 4: t = 0.001 does not increase",
    ),
    "one_row.csv": ("t,road_front,road_rear\n0,0,0\n", "at least two are needed"),
    "empty.csv": ("", "the file is empty"),
    "duplicate.csv": ("t,road_front,road_rear,t\n0,0,0,0\n", "column 't' appears twice"),
    "long_line.csv": ("t,road_front,road_rear\n" + "1" * 9000 + "\n", "line 2: longer than"),
}


@needs_cc
def test_sanitizers_clean_on_good_and_bad_input(halfcar, tmp_path):
    folder = halfcar["dir"]
    exe = build(folder, "halfcar", SANITIZE, "example_asan")
    result = run_example(exe, folder / "in.csv", tmp_path / "out.csv")
    assert result.returncode == 0, result.stderr
    assert "runtime error" not in result.stderr and "Sanitizer" not in result.stderr
    assert_same_channels(
        tmp_path / "out.csv",
        python_rk4("halfcar", halfcar["law"], halfcar["t"], halfcar["signals"]),
    )
    result = run_example(exe, folder / "in.csv", tmp_path / "out_dt.csv", "0.004")
    assert result.returncode == 0, result.stderr

    for name, (text, message) in BAD_INPUTS.items():
        (tmp_path / name).write_text(text)
        out = tmp_path / f"out_{name}"
        result = run_example(exe, tmp_path / name, out)
        assert result.returncode == 2, (name, result.stderr)
        assert message in result.stderr and name in result.stderr, (name, result.stderr)
        assert "Sanitizer" not in result.stderr and "runtime error" not in result.stderr, (
            result.stderr
        )
        assert not out.exists(), name
    cases = [
        ((tmp_path / "missing.csv", tmp_path / "o.csv"), "cannot open input file"),
        ((folder / "in.csv", tmp_path / "o.csv", "-1"), "DT: expected a positive step"),
        ((folder / "in.csv", tmp_path / "o.csv", "10"), "longer than the record"),
        ((folder / "in.csv", tmp_path / "no" / "o.csv"), "cannot write output file"),
        ((folder / "in.csv",), "usage:"),
    ]
    for args, message in cases:
        result = run_example(exe, *args)
        assert result.returncode == 2 and message in result.stderr, (args, result.stderr)


def _table_law_file(path: Path) -> Path:
    path.write_text(
        '[damper]\ntype = "table"\nname = "bench-table"\noutside = "linear"\n'
        "velocity = [-1.0, -0.3, 0.0, 0.2, 1.0]\nforce = [-1500.0, -700.0, 0.0, 900.0, 1800.0]\n"
    )
    return path


@needs_cc
def test_quartercar_with_table_damper_file_matches_python(tmp_path):
    law_file = _table_law_file(tmp_path / "table.toml")
    export_c("quartercar", str(law_file), tmp_path)
    exe = build(tmp_path, "quartercar", STRICT, "example")
    t = np.arange(0.0, 2.0 + 5e-4, 1e-3)
    road = 0.04 * np.exp(-((5 * t - 4.0) ** 2) / (2 * 0.3**2)) + 0.003 * np.sin(2 * np.pi * 3 * t)
    write_inputs(tmp_path / "in.csv", t, {"road": road})
    result = run_example(exe, tmp_path / "in.csv", tmp_path / "out.csv")
    assert result.returncode == 0, result.stderr
    assert_same_channels(
        tmp_path / "out.csv", python_rk4("quartercar", load_law(str(law_file)), t, {"road": road})
    )


PROGRESSIVE = (
    'force = "k*d + k3*d^3"',
    'k3 = { value = 4.0e6, unit = "N/m^3", description = "cubic spring stiffness" }\n',
)


@needs_cc
def test_newton_equilibrium_of_a_spec_without_closed_form(tmp_path):
    """A user spec (progressive spring under gravity) has no closed-form equilibrium: the C Newton
    start must agree with Python's, or the run starts off equilibrium and the channels differ."""
    text = (
        Path(generate("quartercar").spec.path)
        .read_text()
        .replace('force = "k*d"', PROGRESSIVE[0])
        .replace("[parameters]\n", "[parameters]\n" + PROGRESSIVE[1])
    )
    spec = tmp_path / "progressive.toml"
    spec.write_text(text)
    export = export_c(spec, "linear", tmp_path / "c")
    assert "#define QUARTERCAR_HAS_EQUILIBRIUM 0" in (tmp_path / "c" / "quartercar.h").read_text()
    exe = build(export.out_dir, "quartercar", STRICT, "example")
    t = np.arange(0.0, 1.0 + 5e-4, 1e-3)
    road = 0.02 * np.sin(2 * np.pi * 2 * t)
    write_inputs(tmp_path / "in.csv", t, {"road": road})
    result = run_example(exe, tmp_path / "in.csv", tmp_path / "out.csv")
    assert result.returncode == 0, result.stderr
    assert_same_channels(
        tmp_path / "out.csv", python_rk4(spec, load_law("linear"), t, {"road": road})
    )


LAWS = [
    load_law("paper"),
    PolynomialDamper(load_law("paper").coefficients, velocity_range=(-0.68, 0.68), outside="hold"),
    PolynomialDamper(
        load_law("paper").coefficients, velocity_range=(-0.68, 0.68), outside="formula"
    ),
    PolynomialDamper((150.0, 2000.0, 0.0), velocity_range=(-0.5, float("inf"))),
    LinearDamper(2417.42),
    TableDamper((-1.0, -0.3, 0.0, 0.2, 1.0), (-1500.0, -700.0, 0.0, 900.0, 1800.0), outside="hold"),
    TableDamper((-1.0, 1.0), (-2000.0, 2500.0)),
]


@needs_cc
@pytest.mark.parametrize("law", LAWS, ids=lambda law: f"{law.type}-{law.outside}")
def test_damper_force_in_c_equals_python(law, tmp_path):
    v = np.concatenate([np.linspace(-2.0, 2.0, 801), [-0.68, 0.68, -1.0, 1.0, 0.0, -0.3, 0.2]])
    src = tmp_path / "damper.c"
    src.write_text(
        "#include <math.h>\n#include <stdio.h>\n#include <stdlib.h>\n"
        "double t_damper_force(double v);\nint t_damper_in_range(double v);\n"
        "void t_damper_range(double *v_min, double *v_max);\n"
        + damper_c.render(law, "t")
        + "int main(int argc, char **argv)\n{\n    int i;\n    for (i = 1; i < argc; ++i) {\n"
        "        double v = strtod(argv[i], NULL);\n"
        '        printf("%.17g %d\\n", t_damper_force(v), t_damper_in_range(v));\n    }\n'
        "    return 0;\n}\n"
    )
    exe = tmp_path / "damper"
    compiled = subprocess.run(
        [CC, *STRICT, "-o", str(exe), str(src), "-lm"], capture_output=True, text=True
    )
    assert compiled.returncode == 0, compiled.stderr
    rows = run_example(exe, *[repr(float(x)) for x in v]).stdout.split("\n")[:-1]
    force = np.array([float(r.split()[0]) for r in rows])
    inside = np.array([int(r.split()[1]) for r in rows], dtype=bool)
    np.testing.assert_array_equal(force, law.force(v))  # the same doubles, the same operations
    lo, hi = law.velocity_range
    np.testing.assert_array_equal(inside, (v >= lo) & (v <= hi))


@needs_cc
def test_library_has_no_state_no_allocation_and_prefixed_names(halfcar, tmp_path):
    folder = halfcar["dir"]
    for src in ("halfcar.c", "halfcar_sim.c"):
        obj = tmp_path / src.replace(".c", ".o")
        subprocess.run([CC, *STRICT, "-c", "-o", str(obj), str(folder / src)], check=True)
        symbols = [
            line.split()
            for line in subprocess.run(
                ["nm", str(obj)], capture_output=True, text=True, check=True
            ).stdout.splitlines()
        ]
        kinds = {s[-2] for s in symbols}
        assert not kinds & {"B", "b", "D", "d", "C"}, (
            src,
            symbols,
        )  # no writable data: no global state
        defined = [s[-1] for s in symbols if s[-2] == "T"]
        assert defined and all(name.startswith("halfcar_") for name in defined), defined
        undefined = {s[-1] for s in symbols if s[0] == "U" and not s[-1].startswith("halfcar_")}
        assert not undefined & {"malloc", "calloc", "realloc", "free"}, undefined
        assert undefined <= {
            "sin",
            "cos",
            "tan",
            "exp",
            "log",
            "pow",
            "sqrt",
            "fabs",
            "atan2",
            "tanh",
        }, undefined


@pytest.mark.skipif(
    CC is None or shutil.which("cmake") is None, reason="needs cmake and a C compiler"
)
def test_cmake_builds_the_example(halfcar, tmp_path):
    folder = halfcar["dir"]
    for cmd in (
        ["cmake", "-S", str(folder), "-B", str(tmp_path), "-DCMAKE_BUILD_TYPE=Release"],
        ["cmake", "--build", str(tmp_path)],
    ):
        result = subprocess.run(cmd, capture_output=True, text=True)
        assert result.returncode == 0, result.stdout + result.stderr
    result = run_example(tmp_path / "example", folder / "in.csv", tmp_path / "out.csv")
    assert result.returncode == 0, result.stderr
    assert_same_channels(
        tmp_path / "out.csv",
        python_rk4("halfcar", halfcar["law"], halfcar["t"], halfcar["signals"]),
    )


def _cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    export_command.register(parser.add_subparsers())
    return parser.parse_args(["export-c", *argv])


def test_command_writes_the_files_and_rejects_bad_input(tmp_path, capsys):
    assert (
        export_command.run(
            _cli(["--spec", "quartercar", "--damper", "linear", "--out", str(tmp_path / "q")])
        )
        == 0
    )
    names = sorted(p.name for p in (tmp_path / "q").iterdir())
    assert names == sorted(
        [
            "quartercar.h",
            "quartercar.c",
            "quartercar_sim.h",
            "quartercar_sim.c",
            "example.c",
            "Makefile",
            "CMakeLists.txt",
        ]
    )
    assert "input columns:  t,road" in capsys.readouterr().out
    header = (tmp_path / "q" / "quartercar_sim.h").read_text()
    assert "double M;  /**< [kg]" in header and "int quartercar_channels(" in header
    # the equations are the C backend's, byte for byte
    assert (tmp_path / "q" / "quartercar.c").read_text() == generate("quartercar").files[
        "quartercar/quartercar.c"
    ]
    (tmp_path / "file").write_text("")
    for argv, message in (
        (["--damper", "magic"], "magic"),
        (["--spec", "nosuchcar"], "nosuchcar"),
        (["--out", str(tmp_path / "file")], "must be a directory"),
    ):
        args = _cli(["--spec", "quartercar", "--out", str(tmp_path / "x"), *argv])
        with pytest.raises(UserError, match=message):
            export_command.run(args)


@needs_cc
@pytest.mark.parametrize(
    "spec,make_signals",
    [
        (
            "qcar_maxwell_boucwen",
            lambda t: {
                "road": 0.03 * np.exp(-(((t - 0.5) / 0.08) ** 2))
                + 0.005 * np.sin(2 * np.pi * 4 * t),
                "u_V": np.clip(np.sin(2 * np.pi * t), 0, None),
            },
        ),
        (
            "friction_stage",
            lambda t: {"u": 0.3 * np.sin(2 * np.pi * 0.7 * t) + 0.1 * np.sin(2 * np.pi * 5 * t)},
        ),
        (
            "damper_rig",
            lambda t: {
                "stroke": 0.01 * np.sin(2 * np.pi * 3 * t),
                "stroke_dot": 0.02 * np.pi * 3 * np.cos(2 * np.pi * 3 * t),
            },
        ),
    ],
    ids=["internal-states", "free-coordinate", "driven-point"],
)
def test_stateful_free_and_driven_specs_match_python_and_are_sanitizer_clean(
    spec, make_signals, tmp_path
):
    """Internal states (Maxwell mount, Bouc-Wen MR damper with a coil voltage), a free coordinate
    (springless stage) and a driven point (damper rig): the C is Python's to 1e-9, ASan/UBSan clean."""
    export_c(spec, "linear", tmp_path)
    t = np.arange(0.0, 1.5 + 5e-4, 1e-3)
    signals = make_signals(t)
    write_inputs(tmp_path / "in.csv", t, signals)
    ref = python_rk4(spec, load_law("linear"), t, signals)
    for flags, name in ((STRICT, "example"), (SANITIZE, "example_asan")):
        exe = build(tmp_path, spec, flags, name)
        result = run_example(exe, tmp_path / "in.csv", tmp_path / f"out_{name}.csv")
        assert result.returncode == 0, result.stderr
        assert "Sanitizer" not in result.stderr and "runtime error" not in result.stderr, (
            result.stderr
        )
        assert_same_channels(tmp_path / f"out_{name}.csv", ref)
