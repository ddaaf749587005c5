"""No lost work (halfcar_opt.outputs): existing outputs are never overwritten without --force,
default folders take the next free name, writes are atomic, paths are checked before the work,
derive never writes into an installed package, JIT scratch files never land in the working folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from halfcar_opt import outputs
from halfcar_opt.cli import main
from halfcar_opt.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


# -- the helper ---------------------------------------------------------------------------------


def test_check_file_refuses_an_existing_file_unless_forced(tmp_path):
    target = tmp_path / "a.csv"
    target.write_text("precious")
    with pytest.raises(UserError, match=r"--out .*a\.csv: file exists.*--force"):
        outputs.check_file(target, False, "--out")
    assert outputs.check_file(target, True, "--out") == target
    assert outputs.check_file(None, False, "--out") is None
    with pytest.raises(UserError, match="give a file name"):
        outputs.check_file("", False, "--json")
    with pytest.raises(UserError, match="is a folder"):
        outputs.check_file(tmp_path, True, "--json")


def test_check_folder_and_default_folder_names(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    with pytest.raises(UserError, match="not empty"):
        outputs.check_folder(tmp_path / "full", False, "--out")
    assert outputs.check_folder(tmp_path / "full", True, "--out") == tmp_path / "full"
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="must be a directory"):
        outputs.check_folder(tmp_path / "file", True, "--out")
    assert outputs.default_folder("paper", tmp_path) == tmp_path / "paper_out"
    (tmp_path / "paper_out").mkdir()
    assert outputs.default_folder("paper", tmp_path) == tmp_path / "paper_out"  # empty: reused
    (tmp_path / "paper_out" / "report.md").write_text("first")
    assert outputs.default_folder("paper", tmp_path) == tmp_path / "paper_out-2"
    (tmp_path / "paper_out-2").write_text("a file of that name")
    assert outputs.default_folder("paper", tmp_path) == tmp_path / "paper_out-3"


def test_atomic_file_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError), outputs.atomic_file(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    with outputs.atomic_file(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".csv" and tmp.name.startswith(".")
        tmp.write_text("new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]


def test_staged_folder_moves_in_at_the_end_and_keeps_other_files(tmp_path):
    out = tmp_path / "report"
    with pytest.raises(RuntimeError), outputs.staged_folder(out) as stage:
        (stage / "a.md").write_text("half")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []
    with outputs.staged_folder(out) as stage:
        (stage / "a.md").write_text("one")
        (stage / "figs").mkdir()
        (stage / "figs" / "f.png").write_text("png")
    out.joinpath("mine.txt").write_text("user's own file")
    with outputs.staged_folder(out) as stage:  # a --force rerun: same names replaced, others kept
        (stage / "a.md").write_text("two")
    assert _snapshot(out) == {"a.md": b"two", "figs/f.png": b"png", "mine.txt": b"user's own file"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


# -- every command, run twice ---------------------------------------------------------------------


def _twice(argv: list[str], target: Path, capsys) -> None:
    """First run writes ``target``; the same run again exits 2 and leaves it byte for byte."""
    assert main(argv) == 0
    before = target.read_bytes()
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err
    assert target.read_bytes() == before


def test_explicit_outputs_are_never_overwritten(tmp_path, capsys):
    csv, png = tmp_path / "run.csv", tmp_path / "run.png"
    _twice(["simulate", "--duration", "0.5", "--integrator", "rk4", "--out", str(csv)], csv, capsys)
    _twice(
        ["simulate", "--duration", "0.5", "--integrator", "rk4", "--plot", str(png)], png, capsys
    )
    bench = tmp_path / "bench.csv"
    bench.write_text("v,F\n" + "".join(f"{v / 10:g},{2400 * v / 10:g}\n" for v in range(-6, 7)))
    law = tmp_path / "law.toml"
    _twice(["fit", "damper", str(bench), "--order", "3", "--out-law", str(law)], law, capsys)
    assert (
        main(["fit", "damper", str(bench), "--order", "1", "--out-law", str(law), "--overwrite"])
        == 0
    )
    study = tmp_path / "study.json"
    _twice(
        ["study", "damping", "--values", "1000,3000", "--speeds", "5", "--json", str(study)],
        study,
        capsys,
    )
    export = tmp_path / "c"
    assert (
        main(["export-c", "--spec", "quartercar", "--damper", "linear", "--out", str(export)]) == 0
    )
    before = _snapshot(export)
    assert (
        main(["export-c", "--spec", "quartercar", "--damper", "paper", "--out", str(export)]) == 2
    )
    assert "not empty" in capsys.readouterr().err and _snapshot(export) == before
    assert (
        main(
            [
                "export-c",
                "--spec",
                "quartercar",
                "--damper",
                "paper",
                "--out",
                str(export),
                "--force",
            ]
        )
        == 0
    )
    assert _snapshot(export) != before


def test_output_folder_is_checked_before_any_computation(tmp_path, capsys):
    """optimize and study used to compute everything first; now a bad path fails at once."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    for argv in (
        ["optimize", "damper", "--out-law", str(blocker / "law.toml")],
        ["optimize", "force", "--json", str(blocker / "o.json")],
        ["study", "damping", "--plot", str(blocker / "s.png")],
        ["paper", "--out", str(blocker)],
    ):
        start = time.perf_counter()
        assert main(argv) == 2, argv
        assert str(blocker) in capsys.readouterr().err
        assert time.perf_counter() - start < 5, argv


def test_default_outputs_run_twice_lose_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [
        "optimize",
        "damper",
        "--scenarios",
        "sine@20",
        "--duration",
        "2",
        "--dt",
        "0.01",
        "--starts",
        "0",
        "--order",
        "3",
    ]
    assert main(argv) == 0
    first = tmp_path / "optimize_damper_out" / "optimal_damper.toml"
    kept = first.read_bytes()
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "writing into optimize_damper_out-2/" in out
    assert first.read_bytes() == kept
    assert (tmp_path / "optimize_damper_out-2" / "optimal_damper.toml").is_file()
    # paper, the main job, run twice with its default output: test_cli_simulate.py
    # nothing else in the working folder: no JIT scratch files (jit_tmp*.c, *.so)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "optimize_damper_out",
        "optimize_damper_out-2",
    ]


# -- derive ---------------------------------------------------------------------------------------


def test_derive_writes_into_the_user_cache_outside_a_checkout(tmp_path, monkeypatch, capsys):
    from derive import generate
    from halfcar_opt.commands.derive import in_source_checkout

    assert in_source_checkout(generate.GENERATED_DIR)  # this test runs from the checkout
    installed = tmp_path / "site-packages" / "generated"
    installed.mkdir(parents=True)
    assert not in_source_checkout(installed)
    monkeypatch.setattr(generate, "GENERATED_DIR", installed)
    monkeypatch.setenv("HALFCAR_OPT_CACHE", str(tmp_path / "cache"))
    assert main(["derive", "quartercar"]) == 0
    assert "user cache" in capsys.readouterr().out
    assert list(installed.iterdir()) == []
    assert (tmp_path / "cache" / "generated" / "quartercar" / "model.py").is_file()


# -- JIT scratch files ----------------------------------------------------------------------------

JIT_SCRIPT = """
import os, signal, casadi as ca
from halfcar_opt.optimize.ride_problem import jit_options
x = ca.SX.sym("x", 3)
f = ca.Function("f", [x], [ca.sumsqr(x) * ca.sin(x[0])], jit_options())
print(float(f([1, 2, 3])), flush=True)
if os.environ.get("KILL"):
    os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.parametrize("kill", [False, True])
def test_jit_compile_leaves_the_working_folder_clean(tmp_path, kill):
    """An optimize-style JIT compile, even SIGKILLed, leaves no jit_tmp*.c or *.so in the cwd."""
    work, cache = tmp_path / "work", tmp_path / "cache"
    work.mkdir()
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "HALFCAR_OPT_CACHE": str(cache),
        **({"KILL": "1"} if kill else {}),
    }
    proc = subprocess.run(
        [sys.executable, "-c", JIT_SCRIPT],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == (-9 if kill else 0), proc.stderr
    assert float(proc.stdout) == pytest.approx(14 * 0.8414709848, rel=1e-9)
    assert list(work.iterdir()) == []
    assert (cache / "jit").is_dir()
    # the next run removes the folder the killed process left behind
    subprocess.run(
        [sys.executable, "-c", JIT_SCRIPT],
        cwd=work,
        capture_output=True,
        timeout=120,
        env={**env, "KILL": ""},
        check=True,
    )
    assert len(list((cache / "jit").iterdir())) <= 1


def test_json_outputs_of_a_forced_rerun_are_complete(tmp_path):
    """--force replaces a result whole (atomic rename), never a half-written mix."""
    target = tmp_path / "r.json"
    target.write_text("{}")
    outputs.write_text(target, json.dumps({"a": 1}))
    assert json.loads(target.read_text()) == {"a": 1}
