"""Generated code: up to date (`derive --check`), stale detection, byte-determinism across hash
seeds, the spec's sha256 recorded, and the C backend compiling cleanly and agreeing with Python."""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from derive.generate import GENERATED_DIR, shipped_specs
from halfcar_opt.cli import main
from halfcar_opt.engine.model import load_model

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [p.stem for p in shipped_specs()]
GCC = shutil.which("gcc")


def test_shipped_specs_are_the_four_models():
    assert set(SHIPPED) >= {"halfcar", "quartercar", "oscillator", "fullcar"}


def test_check_passes_on_committed_tree(capsys):
    assert main(["derive", "--check"]) == 0
    out = capsys.readouterr().out
    for name in SHIPPED:
        assert f"{name}: up to date" in out


@pytest.fixture
def halfcar_copy(tmp_path: Path) -> Path:
    """A private copy of generated/halfcar to break (the real generated/ is never touched)."""
    out = tmp_path / "gen"
    shutil.copytree(GENERATED_DIR / "halfcar", out / "halfcar")
    return out


def test_check_names_an_edited_file(halfcar_copy, capsys):
    assert main(["derive", "halfcar", "--check", "--out", str(halfcar_copy)]) == 0
    capsys.readouterr()
    edited = halfcar_copy / "halfcar" / "halfcar.c"
    edited.write_text(edited.read_text().replace("xdot[4] =", "xdot[4] = 1.0 +", 1))
    assert main(["derive", "halfcar", "--check", "--out", str(halfcar_copy)]) == 1
    out = capsys.readouterr().out
    assert "halfcar: STALE (1 file(s))" in out
    assert str(edited) in out
    assert "model.py" not in out


def test_check_names_missing_and_extra_files(halfcar_copy, capsys):
    (halfcar_copy / "halfcar" / "equations.md").unlink()
    (halfcar_copy / "halfcar" / "leftover.py").write_text("x = 1\n")
    assert main(["derive", "halfcar", "--check", "--out", str(halfcar_copy)]) == 1
    out = capsys.readouterr().out
    assert "equations.md" in out and "leftover.py" in out


def test_check_detects_a_changed_spec(halfcar_copy, tmp_path, capsys):
    spec = tmp_path / "specs" / "halfcar.toml"
    spec.parent.mkdir()
    text = (ROOT / "derive" / "specs" / "halfcar.toml").read_text()
    spec.write_text(text.replace("k = { value = 52250.0", "k = { value = 52251.0", 1))
    assert main(["derive", str(spec), "--check", "--out", str(halfcar_copy)]) == 1
    out = capsys.readouterr().out
    for name in ("model.py", "halfcar.c", "halfcar.h", "equations.md"):
        assert str(halfcar_copy / "halfcar" / name) in out
    # regenerating into the copy rewrites exactly those four files
    assert main(["derive", str(spec), "--out", str(halfcar_copy), "--force"]) == 0
    assert "4 of 5 file(s) changed" in capsys.readouterr().out


def test_generation_is_byte_identical_across_hash_seeds(tmp_path):
    names = ["halfcar"]
    procs = []
    for seed in ("0", "4242"):
        env = {**os.environ, "PYTHONHASHSEED": seed}
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "halfcar_opt",
                    "derive",
                    *names,
                    "--out",
                    str(tmp_path / seed),
                ],
                cwd=ROOT,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
            )
        )
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    for name in names:
        files = sorted(p.name for p in (tmp_path / "0" / name).iterdir())
        assert files == sorted(p.name for p in (tmp_path / "4242" / name).iterdir())
        for f in files:
            a = (tmp_path / "0" / name / f).read_bytes()
            assert a == (tmp_path / "4242" / name / f).read_bytes(), f
            assert a == (GENERATED_DIR / name / f).read_bytes(), f


@pytest.mark.parametrize("name", SHIPPED)
def test_generated_files_record_the_spec_sha256(name):
    digest = hashlib.sha256((ROOT / "derive" / "specs" / f"{name}.toml").read_bytes()).hexdigest()
    module = load_model(name).module
    assert digest == module.SPEC_SHA256
    assert f"spec sha256 {digest}" in (GENERATED_DIR / name / f"{name}.c").read_text()
    assert f"spec sha256 {digest}" in (GENERATED_DIR / name / f"{name}.h").read_text()
    assert digest[:16] in (GENERATED_DIR / name / "equations.md").read_text()


def test_equations_md_points_out_the_seed_typos():
    text = (GENERATED_DIR / "halfcar" / "equations.md").read_text()
    assert "typos" in text and "F_D11" in text and "z_22" in text


# -- C backend ----------------------------------------------------------------------------------
needs_gcc = pytest.mark.skipif(GCC is None, reason="no C compiler (gcc) on PATH")


@needs_gcc
@pytest.mark.parametrize("name", SHIPPED)
def test_c_compiles_without_warnings(tmp_path, name):
    proc = subprocess.run(
        [
            GCC,
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-c",
            str(GENERATED_DIR / name / f"{name}.c"),
            "-o",
            str(tmp_path / f"{name}.o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


def _c_library(tmp_path: Path, name: str) -> ctypes.CDLL:
    lib = tmp_path / f"lib{name}.so"
    subprocess.run(
        [
            GCC,
            "-std=c99",
            "-O2",
            "-shared",
            "-fPIC",
            str(GENERATED_DIR / name / f"{name}.c"),
            "-o",
            str(lib),
            "-lm",
        ],
        check=True,
        capture_output=True,
    )
    return ctypes.CDLL(str(lib))


def _call(fun, n_out: int, *arrays: np.ndarray) -> np.ndarray:
    out = np.zeros(max(n_out, 1))
    ptr = ctypes.POINTER(ctypes.c_double)
    args = [np.ascontiguousarray(a, dtype=float) for a in arrays]
    fun(*[a.ctypes.data_as(ptr) for a in args], out.ctypes.data_as(ptr))
    return out[:n_out]


@needs_gcc
@pytest.mark.parametrize("name", SHIPPED)
def test_c_agrees_with_python(tmp_path, name):
    model = load_model(name)
    lib = _c_library(tmp_path, name)
    rng = np.random.default_rng(7)
    for _ in range(10):
        p = model.param_defaults * rng.uniform(0.5, 2.0, model.np) + (model.param_defaults == 0)
        x = rng.normal(0, 0.05, model.nx)
        u, F = rng.normal(0, 0.05, max(model.nu, 1)), rng.normal(0, 1000, max(model.nf, 1))
        u, F = u[: model.nu], F[: model.nf]
        for fun, n, args, ref in [
            ("rhs", model.nx, (x, u, F, p), model.rhs(x, u, F, p)),
            ("outputs", model.ny, (x, u, F, p), model.outputs_absolute(x, u, F, p)),
            ("port_kinematics", 2 * model.nf, (x, u, p), model.port_kinematics(x, u, p)),
            ("energy", 1, (x, u, p), [model.energy(x, u, p)]),
        ]:
            got = _call(getattr(lib, f"{name}_{fun}"), n, *args)
            np.testing.assert_allclose(
                got,
                ref,
                rtol=1e-12,
                atol=1e-12 * (1 + np.max(np.abs(ref), initial=0)),
                err_msg=f"{name}_{fun}",
            )
    if model.module.EQUILIBRIUM_CLOSED_FORM:
        p = model.param_defaults
        np.testing.assert_allclose(
            _call(lib[f"{name}_equilibrium"], model.nq, p), model.equilibrium(p), rtol=1e-12
        )


def test_specs_differing_only_in_values_share_one_derivation(tmp_path, monkeypatch):
    """The derivation cache is keyed by structure: a spec that differs only in parameter values
    is not derived again and gets its own defaults (its equilibrium is the one of the first
    model at those parameters); values that break a check of the derivation still give the
    derivation's error."""
    import derive.generate

    monkeypatch.setenv("HALFCAR_OPT_CACHE", str(tmp_path / "cache"))
    text = (ROOT / "tests" / "specs" / "mass_spring_damper.toml").read_text()
    first, other, loose, broken = (tmp_path / f"{n}.toml" for n in ("a", "b", "c", "d"))
    first.write_text(text)
    other.write_text("# another header\n" + text.replace("value = 1000.0", "value = 4000.0"))
    loose.write_text(text.replace("value = 1000.0", "value = -1.0"))
    broken.write_text(text.replace("value = 1000.0", "value = 0.0"))
    a = load_model(first)
    derived = []
    real = derive.generate.generate
    monkeypatch.setattr(derive.generate, "generate", lambda p: derived.append(p) or real(p))
    b = load_model(other)
    assert derived == []
    assert b.param_defaults.tolist() == [1.0, 20.0, 4000.0]
    assert hashlib.sha256(other.read_bytes()).hexdigest() == b.module.SPEC_SHA256
    x = a.x_equilibrium(a.params(k=4000.0))
    u = np.array([2.0])
    np.testing.assert_allclose(
        b.rest_state(b.param_defaults, u), a.rest_state(a.params(k=4000.0), u)
    )
    assert b.rest_state(b.param_defaults, u)[0] == pytest.approx(2.0 / 4000.0)  # u / k
    np.testing.assert_array_equal(b.x_equilibrium(b.param_defaults), x)
    with pytest.raises(Exception, match=r"parameters\.k\.value\] value -1.0 lies outside"):
        load_model(loose)
    with pytest.raises(Exception, match="no static equilibrium"):
        load_model(broken)
    assert [p.name for p in derived] == [
        "d.toml"
    ]  # the check at the new defaults failed: derived afresh
