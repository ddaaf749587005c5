"""Results people can parse: one JSON writer (NaN -> null, ``schema_version``), JSON Schemas shipped
for every command and every command's JSON validating against its schema, CSV headers ``name [unit]``.

The JSON of ``fit model``, ``fit damper``, ``optimize force``, ``optimize damper`` and ``study
damping`` is validated where their tests write it (test_estimation, test_damper_fit,
test_optimal_force, test_optimal_damper, test_sweep); ``diagnose``, ``prove`` and ``bench`` here.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest

from halfcar_opt import cli, results
from halfcar_opt.engine.recording import read_recording

COMMANDS = [
    "fit model",
    "fit damper",
    "diagnose",
    "diagnose records",
    "optimize force",
    "optimize damper",
    "study damping",
    "bench",
    "prove",
]


def test_nan_and_numpy_become_plain_json(tmp_path):
    data = {
        "a": float("nan"),
        "b": [np.float64(1.5), np.inf, -np.inf],
        "c": np.arange(3),
        "d": (np.bool_(True),),
        "e": {1: np.int64(4)},
        "f": tmp_path,
    }
    path = results.write_json(tmp_path / "x.json", "bench", data)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    doc = json.loads(text)
    assert doc == {
        "schema_version": results.SCHEMA_VERSION,
        "command": "bench",
        "a": None,
        "b": [1.5, None, None],
        "c": [0, 1, 2],
        "d": [True],
        "e": {"1": 4},
        "f": str(tmp_path),
    }
    assert list(doc)[:2] == ["schema_version", "command"]
    with pytest.raises(TypeError, match="cannot write object"):
        results.jsonable(object())


def test_one_json_writer():
    """No command module or workflow writes JSON itself: json.dumps lives in results.py only."""
    root = Path(__file__).resolve().parents[1] / "halfcar_opt"
    writers = [
        str(p.relative_to(root))
        for p in root.rglob("*.py")
        if "json.dump(" in p.read_text() or "json.dumps(" in p.read_text()
    ]
    # damper_report.py quotes a TOML string with json.dumps, it writes no JSON result (TOML files go
    # through derive.spec_writer); bench/export_c_speed.py writes the benchmark's own file under
    # benchmarks/results/ (not yet moved onto results.py: it has no schema); engine/model.py hashes
    # a spec's structure as canonical (sorted) JSON text, it writes no file
    assert sorted(writers) == [
        "bench/export_c_speed.py",
        "engine/model.py",
        "fit/damper_report.py",
        "results.py",
    ], writers


@pytest.mark.parametrize("command", COMMANDS)
def test_every_schema_is_a_valid_draft_2020_12_schema(command):
    s = results.schema(command)
    jsonschema.Draft202012Validator.check_schema(s)
    assert s["properties"]["schema_version"] == {"const": results.SCHEMA_VERSION}
    assert s["properties"]["command"] == {"const": command}
    assert {"schema_version", "command"} <= set(s["required"])


def test_schemas_catch_a_wrong_document():
    good = {
        "schema_version": 1,
        "command": "study damping",
        "parameter": "c",
        "runs": 1,
        "runner": "threads",
        "elapsed_s": 0.1,
        "spec": {
            "weighting": "iso2631",
            "pitch_weight_m": 0.0,
            "rattle_m": 0.1,
            "tyre_contact": True,
            "force_max_N": None,
            "c_max_Ns_per_m": 1e4,
        },
        "dt": 0.01,
        "values": [1.0],
        "speeds": [5.0],
        "roads": ["bump"],
        "best_per_speed": [],
        "pareto_runs": 1,
        "feasible_runs": 1,
    }
    results.validate(good)
    for broken in (
        {**good, "schema_version": 2},
        {k: v for k, v in good.items() if k != "runs"},
        {**good, "runs": "one"},
        {**good, "command": "bench"},
    ):
        with pytest.raises(jsonschema.ValidationError):
            results.validate(broken)


def _oscillator_csv(path: Path, n: int = 1500, fs: float = 500.0) -> Path:
    """A short oscillator record (spec defaults, smooth random input, small noise)."""
    import warnings

    from halfcar_opt.engine.excitation import SampledExcitation
    from halfcar_opt.engine.integrators import Simulator
    from halfcar_opt.engine.model import load_model
    from halfcar_opt.engine.system import ClosedLoop

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = load_model("oscillator")
    rng = np.random.default_rng(5)
    t = np.arange(n) / fs
    u = np.convolve(rng.normal(size=n + 10), np.ones(10) / 10, mode="valid")[:n]
    y = (
        Simulator(ClosedLoop(m, None), SampledExcitation(m, t, {"u": u}), t, "cvodes")
        .run(m.params())
        .channel("y")
    )
    results.write_csv(
        path,
        pd.DataFrame({"t": t, "u": u, "y": y + 1e-3 * np.std(y) * rng.normal(size=n)}),
        {"t": "s", "u": "V", "y": "V"},
        float_format="%.17g",
    )
    return path


@pytest.fixture(scope="module")
def diagnosis(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("diag")
    rec = _oscillator_csv(folder / "osc.csv")
    out = folder / "d.json"
    assert (
        cli.main(
            [
                "diagnose",
                str(rec),
                "--spec",
                "oscillator",
                "--effects",
                "progressive_spring",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    return json.loads(out.read_text())


def test_diagnose_json_validates(diagnosis):
    results.validate(diagnosis)
    assert diagnosis["command"] == "diagnose" and diagnosis["verdict"]["effect"]


def test_prove_json_validates(tmp_path, monkeypatch, diagnosis):
    """prove.json through the real writer; the diagnoses are the one above (a full prove takes minutes)."""
    from concurrent.futures import Executor, Future

    from halfcar_opt.diagnose import prove
    from halfcar_opt.diagnose import prove_truth as pt
    from halfcar_opt.diagnose.prove_settings import QUICK

    class Inline(Executor):
        def __init__(self, max_workers: int = 1, mp_context=None):
            pass

        def submit(self, fn, *args, **kwargs):
            fut: Future = Future()
            fut.set_result(fn(*args, **kwargs))
            return fut

    made = {
        "none": (prove.Case("none", pt.TruthCase("none"), group="clean", size=0.0), "none.csv"),
        "stiff": (prove.Case("stiff", pt.TruthCase("none"), ("k", 1.0), size=3.0), "stiff.csv"),
    }

    def job(case, out, settings):
        timing = dict.fromkeys(
            ("simulate_s", "diagnose_s", "simulate_cpu_s", "diagnose_cpu_s"), 1.0
        )
        c, name = made[case.name]
        return {"case": c, "path": out / name, "result": diagnosis, "error": None,
                "time": timing, "warnings": ["UserWarning: a warning (x2)"]}  # fmt: skip

    monkeypatch.setattr(prove, "plan", lambda settings: [c for c, _ in made.values()])
    monkeypatch.setattr(prove, "_record_job", job)
    monkeypatch.setattr(prove, "ProcessPoolExecutor", Inline)
    prove.run(tmp_path, QUICK, workers=1, say=lambda line: None)
    summary = json.loads((tmp_path / "prove.json").read_text())
    results.validate(summary)
    assert summary["records"][1]["parameter"]["name"] == "k"
    assert summary["warnings"]["UserWarning: a warning"] == ["none.csv", "stiff.csv"]
    results.validate(json.loads((tmp_path / "none.diagnosis.json").read_text()))


def test_bench_json_validates(tmp_path, monkeypatch):
    """The real command on a 1 s problem instead of 10 s (the document has the same fields)."""
    from halfcar_opt.bench import benchmark
    from halfcar_opt.bench.cases import load_cases

    monkeypatch.setattr(benchmark, "DURATION", 1.0)
    out = tmp_path / "bench.json"
    # every case but the optimisation commands (minutes each; bench_optimisation tests time one)
    only = ",".join(k for k, c in load_cases().items() if c.group != "optimisation")
    argv = ["bench", "--repeats", "1", "--no-export-c", "--only", only, "--json", str(out)]
    assert cli.main(argv) == 0
    doc = json.loads(out.read_text())
    results.validate(doc)
    assert doc["cvodes"]["speedup"] > 1


def test_csv_headers_carry_units_and_read_back(tmp_path):
    frame = pd.DataFrame(
        {"t": [0.0, 0.1], "body_acc": [1.0, 2.0], "ratio": [0.5, 0.25], "law": ["a", "b"]}
    )
    path = results.write_csv(
        tmp_path / "x.csv", frame, {"t": "s", "body_acc": "m/s^2", "ratio": "", "law": None}
    )
    assert path.read_text().splitlines()[0] == "t [s],body_acc [m/s^2],ratio [-],law"
    with pytest.raises(KeyError, match="no unit for CSV column"):
        results.write_csv(tmp_path / "y.csv", frame, {"t": "s"})


def _parse(command_module, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    command_module.register(parser.add_subparsers())
    return parser.parse_args(argv)


def test_simulate_csv_has_units_and_reads_back_as_a_recording(tmp_path):
    from halfcar_opt.commands import simulate

    out = tmp_path / "run.csv"
    args = _parse(
        simulate,
        [
            "simulate",
            "--spec",
            "quartercar",
            "--damper",
            "linear",
            "--duration",
            "0.5",
            "--out",
            str(out),
        ],
    )
    assert simulate.run(args) == 0
    head = out.read_text().splitlines()[0].split(",")
    assert head[0] == "t [s]" and "body_acc [m/s^2]" in head and "damper_force [N]" in head
    assert all("[" in h for h in head)
    rec = read_recording(out)
    assert "body_acc" in rec.channels and rec.units["body_acc"] == "m/s^2" and rec.units["t"] == "s"
    assert math.isclose(rec.dt, 1e-3)


@pytest.mark.parametrize(
    "argv",
    [
        [
            "study",
            "speed",
            "--spec",
            "quartercar",
            "--speeds",
            "5,10",
            "--duration",
            "2",
            "--dt",
            "0.005",
            "--window-start",
            "1",
        ],
        [
            "study",
            "frequency",
            "--spec",
            "quartercar",
            "--input",
            "road",
            "--outputs",
            "body_acc",
            "--freqs",
            "0.5:10:5",
        ],
    ],
    ids=lambda a: " ".join(a[:2]),
)
def test_study_json_validates(argv, tmp_path):
    """The newer study commands write strict JSON that validates against their shipped schema."""
    from halfcar_opt import cli

    out = tmp_path / "r.json"
    assert cli.main([*argv, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["command"] == " ".join(argv[:2])
    results.validate(doc)
