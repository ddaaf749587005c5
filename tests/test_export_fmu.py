"""``export-fmu``: the FMU validates with fmpy, its Model Exchange and Co-Simulation interfaces
reproduce a recording-driven ``simulate`` to 1e-6 relative RMS on a bump run, parameters are
tunable, the binary is sanitizer-clean, bad input exits 2.

Why drivers of our own (fmpy's FMU2Model / FMU2Slave classes) and not only ``fmpy.simulate_fmu``:
``simulate_fmu`` holds inputs constant between output points, and in Model Exchange its CVode
integrates past each output point before the next input is applied, so a continuously varying
road is reproduced only to O(dt) (measured: 0.5 % relative RMS at 1 ms); its Co-Simulation loop
cannot pass input derivatives for other than nine inputs (fmpy 0.3.32 allocates nine).  The
drivers below apply the same piecewise-linear input as the Python side: ME evaluates it at every
right-hand-side call, CS passes it as value plus first derivative per step.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Model, FMU2Slave  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

from halfcar_opt.commands import export_fmu as export_command  # noqa: E402
from halfcar_opt.engine.dampers import load_law  # noqa: E402
from halfcar_opt.engine.excitation import RoadExcitation, SampledExcitation  # noqa: E402
from halfcar_opt.engine.integrators import Simulator  # noqa: E402
from halfcar_opt.engine.model import load_model  # noqa: E402
from halfcar_opt.engine.roads import BumpRoad  # noqa: E402
from halfcar_opt.engine.system import ClosedLoop  # noqa: E402
from halfcar_opt.errors import UserError  # noqa: E402
from halfcar_opt.export_c.fmu import export_fmu, fmi2_headers  # noqa: E402

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler: cannot build the FMU binary")
TOL = 1e-6  # the bar: relative RMS of every channel
DT = 1e-3  # sample interval of the recorded road [s]


def relative_rms(want: np.ndarray, got: np.ndarray) -> float:
    """RMS of the difference over the RMS of the reference."""
    return float(np.sqrt(np.mean((got - want) ** 2)) / np.sqrt(np.mean(want**2)))


def bump_recording(
    spec: str, duration: float, speed: float = 5.0
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The default bump (0.03 m high, 1 m wide at 5 m) sampled at DT: the recorded road of the run."""
    model = load_model(spec)
    t = np.round(np.arange(0.0, duration + DT / 2, DT), 12)
    u = RoadExcitation(model, BumpRoad(0.03, 1.0, 5.0)).values(t, speed, model.param_defaults)
    return t, {n: u[i] for i, n in enumerate(model.inputs)}


def simulate_recording(
    spec: str,
    damper: str,
    t: np.ndarray,
    signals: dict[str, np.ndarray],
    method: str = "cvodes",
    params: dict[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """``simulate --inputs``: the Python run driven by the recording (linear interpolation)."""
    model = load_model(spec)
    p = model.params(params)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = Simulator(
            ClosedLoop(model, load_law(damper)),
            SampledExcitation(model, t, signals),
            t,
            method,
            rtol=1e-11,
            atol=1e-13,
            compile_c=False,
        )
        frame = sim.run(p, check_range=False).frame()
    return {n: frame[n].to_numpy() for n in model.outputs}


class Driver:
    """One FMU instance through fmpy's low-level classes, variables by name."""

    def __init__(self, path: Path, kind: str, params: dict[str, float] | None = None):
        """Instantiate and initialise; ``params`` by FMU variable name (``p.k``, ``cs_step_max``)."""
        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        cls, ident = (
            (FMU2Model, self.md.modelExchange.modelIdentifier)
            if kind == "ME"
            else (FMU2Slave, self.md.coSimulation.modelIdentifier)
        )
        self.fmu = cls(
            guid=self.md.guid,
            unzipDirectory=extract(str(path)),
            modelIdentifier=ident,
            instanceName=kind,
        )
        self.fmu.instantiate()
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        for name, value in (params or {}).items():
            self.fmu.setReal([self.vr[name]], [value])
        self.fmu.exitInitializationMode()

    def refs(self, prefix: str, names: list[str]) -> list[int]:
        return [self.vr[f"{prefix}.{n}"] for n in names]

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


def run_me(
    path: Path,
    spec: str,
    t: np.ndarray,
    signals: dict[str, np.ndarray],
    params: dict[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """Model Exchange: scipy's DOP853 on fmi2GetDerivatives, inputs interpolated at every call."""
    model = load_model(spec)
    d = Driver(path, "ME", params)
    fmu, uvr, yvr = d.fmu, d.refs("u", model.inputs), d.refs("y", model.outputs)
    U = np.array([signals[n] for n in model.inputs])
    nx = d.md.numberOfContinuousStates
    fmu.enterContinuousTimeMode()

    def set_inputs(time: float) -> None:
        fmu.setReal(uvr, [float(np.interp(time, t, row)) for row in U])

    def rhs(time: float, x: np.ndarray) -> np.ndarray:
        fmu.setTime(time)
        set_inputs(time)
        fmu.setContinuousStates((fmpy.fmi2.fmi2Real * nx)(*x), nx)
        der = (fmpy.fmi2.fmi2Real * nx)()
        fmu.getDerivatives(der, nx)
        return np.array(der)

    x0 = (fmpy.fmi2.fmi2Real * nx)()
    fmu.getContinuousStates(x0, nx)
    sol = solve_ivp(
        rhs, (t[0], t[-1]), np.array(x0), method="DOP853", t_eval=t, rtol=1e-12, atol=1e-14
    )
    assert sol.success, sol.message
    out = np.empty((t.size, len(yvr)))
    for k in range(t.size):
        fmu.setTime(t[k])
        set_inputs(t[k])
        fmu.setContinuousStates((fmpy.fmi2.fmi2Real * nx)(*sol.y[:, k]), nx)
        out[k] = fmu.getReal(yvr)
    d.close()
    return {n: out[:, i] for i, n in enumerate(model.outputs)}


def run_cs(
    path: Path,
    spec: str,
    t: np.ndarray,
    signals: dict[str, np.ndarray],
    params: dict[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """Co-Simulation: one doStep per sample, inputs as value and first derivative (linear in the step)."""
    model = load_model(spec)
    d = Driver(path, "CS", params)
    fmu, uvr, yvr = d.fmu, d.refs("u", model.inputs), d.refs("y", model.outputs)
    U = np.array([signals[n] for n in model.inputs])
    out = np.empty((t.size, len(yvr)))
    fmu.setReal(uvr, list(U[:, 0]))
    out[0] = fmu.getReal(yvr)
    for k in range(t.size - 1):
        h = t[k + 1] - t[k]
        fmu.setReal(uvr, list(U[:, k]))
        fmu.setRealInputDerivatives(uvr, [1] * len(uvr), list((U[:, k + 1] - U[:, k]) / h))
        fmu.doStep(t[k], h)
        out[k + 1] = fmu.getReal(yvr)
    d.close()
    return {n: out[:, i] for i, n in enumerate(model.outputs)}


def worst(ref: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> tuple[float, str]:
    errors = {n: relative_rms(ref[n], got[n]) for n in ref if np.any(ref[n])}
    name = max(errors, key=errors.get)
    return errors[name], name


@pytest.fixture(scope="module")
def halfcar_fmu(tmp_path_factory) -> Path:
    return export_fmu("halfcar", "paper", tmp_path_factory.mktemp("fmu") / "halfcar.fmu").path


def test_fmu_validates_and_describes_the_spec(halfcar_fmu):
    assert validate_fmu(str(halfcar_fmu)) == []
    md = read_model_description(str(halfcar_fmu), validate=True)
    assert md.modelExchange and md.coSimulation
    by_name = {v.name: v for v in md.modelVariables}
    model = load_model("halfcar")
    assert [v.name for v in md.modelVariables if v.causality == "input"] == [
        f"u.{n}" for n in model.inputs
    ]
    assert [v.name for v in md.modelVariables if v.causality == "output"] == [
        f"y.{n}" for n in model.outputs
    ]
    assert by_name["y.body_acc"].unit == "m/s^2" and by_name["u.road_front"].unit == "m"
    assert by_name["y.damper_force_front"].description == "front damper force"
    k = by_name["p.k"]
    assert (k.causality, k.variability, float(k.start), k.unit) == (
        "parameter",
        "tunable",
        52250.0,
        "N/m",
    )
    assert by_name["der(x.y_c)"].derivative is by_name["x.y_c"]
    with zipfile.ZipFile(halfcar_fmu) as z:
        names = set(z.namelist())
        binary = z.extract("binaries/linux64/halfcar.so", halfcar_fmu.parent / "unzipped")
    assert {
        "binaries/linux64/halfcar.so",
        "sources/halfcar_fmi2.c",
        "sources/halfcar_sim.c",
    } <= names
    if shutil.which(
        "nm"
    ):  # the binary exports the FMI functions and nothing else (no clashes in a master)
        symbols = subprocess.run(
            ["nm", "-D", "--defined-only", binary], capture_output=True, text=True, check=True
        ).stdout.split()
        exported = {s for s in symbols if s.startswith("fmi2") or s.startswith("halfcar")}
        assert exported and all(s.startswith("fmi2") for s in exported), exported


@pytest.fixture(scope="module")
def bump_run() -> dict:
    t, signals = bump_recording("halfcar", 3.0)
    return {"t": t, "signals": signals, "ref": simulate_recording("halfcar", "paper", t, signals)}


def test_model_exchange_matches_simulate(halfcar_fmu, bump_run):
    err, name = worst(
        bump_run["ref"], run_me(halfcar_fmu, "halfcar", bump_run["t"], bump_run["signals"])
    )
    assert err < TOL, (err, name)


def test_co_simulation_matches_simulate_and_rk4(halfcar_fmu, bump_run):
    t, signals = bump_run["t"], bump_run["signals"]
    got = run_cs(halfcar_fmu, "halfcar", t, signals)
    err, name = worst(bump_run["ref"], got)
    assert err < TOL, (err, name)
    # doStep is export-c's RK4 step: equal to Python's rk4 on the same grid to rounding
    err, name = worst(simulate_recording("halfcar", "paper", t, signals, "rk4"), got)
    assert err < 1e-11, (err, name)


def test_parameters_are_tunable(halfcar_fmu):
    """A parameter set in initialization mode changes the run (and its equilibrium) as in Python."""
    t, signals = bump_recording("halfcar", 1.5)
    params = {"k": 60000.0, "M": 900.0}
    ref = simulate_recording("halfcar", "paper", t, signals, params=params)
    err, name = worst(
        ref, run_cs(halfcar_fmu, "halfcar", t, signals, {f"p.{k}": v for k, v in params.items()})
    )
    assert err < TOL, (err, name)
    default = simulate_recording("halfcar", "paper", t, signals)
    assert relative_rms(default["body_acc"], ref["body_acc"]) > 1e-2  # the change is visible


def test_quartercar_table_damper_and_simulate_fmu_smoke(tmp_path):
    law = tmp_path / "table.toml"
    law.write_text(
        '[damper]\ntype = "table"\nname = "t"\noutside = "linear"\n'
        "velocity = [-1.0, -0.3, 0.0, 0.2, 1.0]\nforce = [-1500.0, -700.0, 0.0, 900.0, 1800.0]\n"
    )
    path = export_fmu("quartercar", str(law), tmp_path / "q.fmu").path
    assert validate_fmu(str(path)) == []
    t, signals = bump_recording("quartercar", 2.0)
    ref = simulate_recording("quartercar", str(law), t, signals)
    err, name = worst(ref, run_me(path, "quartercar", t, signals))
    assert err < TOL, ("ME", err, name)
    # the table's kinks cost RK4 accuracy: 1e-3 s substeps give 1.8e-5, four substeps per sample pass
    err, name = worst(ref, run_cs(path, "quartercar", t, signals, {"cs_step_max": 2.5e-4}))
    assert err < TOL, ("CS", err, name)
    # fmpy's own loop runs the FMU (inputs held between output points: O(dt) agreement only)
    inp = np.array(
        list(zip(t, signals["road"], strict=True)), dtype=[("time", float), ("u.road", float)]
    )
    for kind in ("ModelExchange", "CoSimulation"):
        res = fmpy.simulate_fmu(
            str(path),
            fmi_type=kind,
            stop_time=2.0,
            output_interval=DT,
            input=inp,
            output=["y.body_disp"],
        )
        assert relative_rms(ref["body_disp"], res["y.body_disp"]) < 2e-2, kind


DRIVER = r"""
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment e, fmi2String name, fmi2Status s, fmi2String cat, fmi2String msg, ...)
{
    va_list ap;
    (void)e; (void)s; (void)cat;
    va_start(ap, msg);
    fprintf(stderr, "%%s: ", name);
    vfprintf(stderr, msg, ap);
    fprintf(stderr, "\n");
    va_end(ap);
}

int main(int argc, char **argv)
{
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2ValueReference vr_u[2] = {%(VR_U)d, %(VR_U)d + 1}, vr_y = %(VR_Y)d, vr_k = %(VR_K)d, bad = 100000;
    fmi2Real u[2], du[2], y, x[%(NX)d], dx[%(NX)d], k = 60000.0, t = 0.0, h = 1e-3;
    fmi2Integer order[2] = {1, 1};
    fmi2Component c;
    int i, j;
    (void)argc;
    if (fmi2Instantiate("bad", fmi2ModelExchange, "{wrong}", "", &cb, 0, 0) != NULL) return 1;
    /* Model Exchange: explicit Euler on fmi2GetDerivatives */
    c = fmi2Instantiate("me", fmi2ModelExchange, argv[1], "", &cb, 0, 0);
    if (c == NULL) return 1;
    fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0);
    fmi2EnterInitializationMode(c);
    fmi2SetReal(c, &vr_k, 1, &k);
    fmi2ExitInitializationMode(c);
    fmi2EnterContinuousTimeMode(c);
    for (i = 0; i < 2000; ++i) {
        t = i * h;
        u[0] = u[1] = 0.08 * (t > 0.5);  /* a kerb: drives the damper past its valid range */
        fmi2SetTime(c, t);
        fmi2SetReal(c, vr_u, 2, u);
        fmi2GetContinuousStates(c, x, %(NX)d);
        fmi2GetDerivatives(c, dx, %(NX)d);
        for (j = 0; j < %(NX)d; ++j) x[j] += h * dx[j];
        fmi2SetContinuousStates(c, x, %(NX)d);
        fmi2GetReal(c, &vr_y, 1, &y);
    }
    if (fmi2GetReal(c, &bad, 1, &y) != fmi2Error) return 1;
    fmi2Terminate(c);
    fmi2FreeInstance(c);
    /* Co-Simulation: doStep with input derivatives, a step of several substeps */
    c = fmi2Instantiate("cs", fmi2CoSimulation, argv[1], "", &cb, 0, 0);
    if (c == NULL) return 1;
    fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0);
    fmi2EnterInitializationMode(c);
    fmi2ExitInitializationMode(c);
    for (i = 0; i < 200; ++i) {
        u[0] = u[1] = 0.0;
        du[0] = du[1] = 0.01;
        fmi2SetReal(c, vr_u, 2, u);
        fmi2SetRealInputDerivatives(c, vr_u, 2, order, du);
        if (fmi2DoStep(c, i * 0.0105, 0.0105, fmi2True) != fmi2OK) return 1;
        fmi2GetReal(c, &vr_y, 1, &y);
    }
    if (fmi2DoStep(c, 0.0, -1.0, fmi2True) != fmi2Error) return 1;
    fmi2Reset(c);
    fmi2FreeInstance(c);
    printf("%%.17g\n", y);
    return 0;
}
"""


def test_sanitizers_clean(tmp_path):
    """The FMU sources under ASan/UBSan, driven through ME and CS by a small C master."""
    from derive.generate import generate
    from halfcar_opt.export_c.fmu import render

    guid, sources = render(generate("halfcar"), load_law("paper"))
    for name, text in sources.items():
        (tmp_path / name).write_text(text)
    md_vars = export_fmu("halfcar", "paper", tmp_path / "h.fmu").path
    vr = {v.name: v.valueReference for v in read_model_description(str(md_vars)).modelVariables}
    (tmp_path / "driver.c").write_text(
        DRIVER % {"VR_U": vr["u.road_front"], "VR_Y": vr["y.body_acc"], "VR_K": vr["p.k"], "NX": 8}
    )
    exe = tmp_path / "driver"
    flags = [
        "-std=c99",
        "-Wall",
        "-Wextra",
        "-Werror",
        "-O1",
        "-g",
        "-fno-omit-frame-pointer",
        "-fsanitize=address,undefined",
        "-fno-sanitize-recover=all",
    ]
    c_files = [str(tmp_path / n) for n in sources if n.endswith(".c")]
    built = subprocess.run(
        [
            CC,
            *flags,
            f"-I{fmi2_headers()}",
            f"-I{tmp_path}",
            "-o",
            str(exe),
            str(tmp_path / "driver.c"),
            *c_files,
            "-lm",
        ],
        capture_output=True,
        text=True,
    )
    assert built.returncode == 0, built.stderr
    result = subprocess.run([str(exe), guid], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Sanitizer" not in result.stderr and "runtime error" not in result.stderr, result.stderr
    assert np.isfinite(float(result.stdout))
    assert "GUID mismatch" in result.stderr
    # leaving the damper law's range is logged, once when it happens and with counts at fmi2Terminate
    assert 'damper law "paper" left its valid range' not in result.stderr  # the name is a C string
    assert (
        "damper law paper left its valid range; it continues by its rule 'linear'" in result.stderr
    )
    assert "was evaluated outside its valid range [-0.68, 0.68] m/s at" in result.stderr


def _cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    export_command.register(parser.add_subparsers())
    return parser.parse_args(["export-fmu", *argv])


def test_command_and_bad_input(tmp_path, capsys):
    out = tmp_path / "q.fmu"
    assert (
        export_command.run(_cli(["--spec", "quartercar", "--damper", "linear", "--out", str(out)]))
        == 0
    )
    text = capsys.readouterr().out
    assert str(out) in text and "linux64" in text and "u.road" in text
    for argv, message in (
        (["--damper", "magic"], "magic"),
        (["--spec", "nosuchcar"], "nosuchcar"),
        (["--out", str(tmp_path / "x.zip")], "supported: .fmu"),
    ):
        args = _cli(["--spec", "quartercar", "--out", str(tmp_path / "x.fmu"), *argv])
        with pytest.raises(UserError, match=message):
            export_command.run(args)


def test_spec_text_cannot_break_the_model_description(tmp_path):
    """Descriptions and units with XML/C metacharacters and a control character: still a valid FMU."""
    from derive.generate import generate

    hostile = 'a <b> & \\"c\\" */ \\u0001 ünïcode </fmiModelDescription>'
    text = Path(generate("quartercar").spec.path).read_text(encoding="utf-8")
    text = text.replace('description = "Quarter-car:', f'description = "{hostile} Quarter-car:', 1)
    text = text.replace('description = "unsprung (wheel) mass"', f'description = "{hostile}"', 1)
    spec = tmp_path / "hostile.toml"
    spec.write_text(text, encoding="utf-8")
    path = export_fmu(spec, "linear", tmp_path / "h.fmu").path
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path), validate=True)
    assert '<b> & "c"' in md.description
    assert {v.name: v for v in md.modelVariables}["p.M_w"].description.startswith("a <b> &")


def test_stateful_bouc_wen_quarter_car(tmp_path):
    """A spec with internal states (Maxwell mount force, Bouc-Wen z of an MR damper driven by a coil
    voltage input): the states are FMU states too, and ME and CS reproduce simulate."""
    spec = "qcar_maxwell_boucwen"
    path = export_fmu(spec, "linear", tmp_path / "bw.fmu").path
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    names = [v.name for v in md.modelVariables]
    assert md.numberOfContinuousStates == 6 and {
        "x.mr_z",
        "der(x.mr_z)",
        "x.mount_F",
        "u.u_V",
    } <= set(names)
    t = np.round(np.arange(0.0, 2.0 + DT / 2, DT), 12)
    signals = {
        "road": 0.03 * np.exp(-(((t - 0.6) / 0.08) ** 2)),
        "u_V": 0.5 + 0.5 * np.sin(2 * np.pi * t),
    }
    ref = simulate_recording(spec, "linear", t, signals)
    err, name = worst(ref, run_me(path, spec, t, signals))
    assert err < TOL, ("ME", err, name)
    err, name = worst(ref, run_cs(path, spec, t, signals, {"cs_step_max": 2.5e-4}))
    assert err < TOL, ("CS", err, name)
