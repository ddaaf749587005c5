"""The options several commands share (halfcar_opt/cli_options.py): ``--spec`` and ``--damper``,
and the damper-law rule: no silent car damper on a spec that is not a car."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from halfcar_opt.cli import main
from halfcar_opt.cli_options import damper_choice
from halfcar_opt.engine.formats import split_unit
from halfcar_opt.errors import UserError


@pytest.mark.parametrize(
    ("spec", "expected"),
    [("halfcar", "paper"), ("quartercar", "paper"), ("fullcar", "paper"), ("oscillator", "paper")],
)
def test_a_road_vehicle_or_a_spec_without_damper_ports_gets_the_car_default(spec, expected):
    assert damper_choice(spec, None) == expected
    assert damper_choice(spec, None, car_default="linear") == "linear"
    assert damper_choice(spec, "my_law.toml") == "my_law.toml"  # given: used as given


@pytest.mark.parametrize(("spec", "port"), [("seat", "seat_damper"), ("damper_rig", "damper")])
def test_a_damper_port_off_a_car_needs_a_law(spec, port):
    with pytest.raises(UserError, match=rf"damper port\(s\) {port} .*--damper none"):
        damper_choice(spec, None)
    assert damper_choice(spec, "none") == "none"


def _floor(tmp_path: Path) -> Path:
    t = np.arange(0, 2.0 + 1e-9, 0.005)
    floor = tmp_path / "floor.csv"
    pd.DataFrame({"t": t, "floor": 0.004 * np.sin(2 * np.pi * 2.9 * t)}).to_csv(floor, index=False)
    return floor


def _read(path: Path) -> pd.DataFrame:
    frame = pd.read_csv(path)
    frame.columns = [split_unit(c)[0] for c in frame.columns]
    return frame


def test_simulate_seat_asks_for_its_damper_and_none_is_zero_force(tmp_path, capsys):
    floor = _floor(tmp_path)
    run = ["simulate", "--spec", "seat", "--inputs", str(floor), "--integrator", "rk4"]
    assert main(run) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "seat_damper" in err and "--damper none" in err
    none, paper = tmp_path / "none.csv", tmp_path / "paper.csv"
    assert main([*run, "--damper", "none", "--out", str(none)]) == 0
    assert "damper none" in capsys.readouterr().out
    assert main([*run, "--damper", "paper", "--out", str(paper)]) == 0
    a, b = _read(none), _read(paper)
    assert np.all(a["seat_damper_force"] == 0.0) and np.any(b["seat_damper_force"] != 0.0)
    assert not np.allclose(a["seat_acc"], b["seat_acc"])  # the law matters: it is a choice


def test_the_python_api_follows_the_same_rule(tmp_path):
    import halfcar_opt as hc

    sc = hc.Scenario(speed=1.0, spec="seat", inputs=str(_floor(tmp_path)), integrator="rk4")
    with pytest.raises(UserError, match="seat_damper"):
        hc.simulate(sc)
    run = hc.simulate(hc.Scenario(speed=1.0, spec="seat", inputs=sc.inputs, damper="none"))
    assert np.all(run["seat_damper_force"] == 0.0)


def test_simulate_halfcar_keeps_the_paper_default(capsys):
    run = ["simulate", "--road", "sine", "--speed", "12.5", "--duration", "0.2", "--integrator"]
    assert main([*run, "rk4"]) == 0
    assert ", damper paper, " in capsys.readouterr().out


def test_exports_refuse_a_seat_without_a_law_before_writing(tmp_path, capsys):
    out = tmp_path / "seat_c"
    assert main(["export-c", "--spec", "seat", "--out", str(out)]) == 2
    assert "seat_damper" in capsys.readouterr().err and not out.exists()
    fmu = tmp_path / "seat.fmu"
    assert main(["export-fmu", "--spec", "seat", "--out", str(fmu)]) == 2
    assert "seat_damper" in capsys.readouterr().err and not fmu.exists()


def test_export_fmu_never_overwrites(tmp_path, capsys):
    fmu = tmp_path / "q.fmu"
    fmu.write_bytes(b"keep me")
    assert main(["export-fmu", "--spec", "quartercar", "--out", str(fmu)]) == 2
    err = capsys.readouterr().err
    assert "file exists" in err and "--force" in err and fmu.read_bytes() == b"keep me"


def test_export_commands_share_the_spec_and_damper_options():
    """export-c and export-fmu take --spec and --damper from the one shared block."""
    from halfcar_opt.cli import build_parser

    parser = build_parser()
    for command, out in (("export-c", "d"), ("export-fmu", "x.fmu")):
        args = parser.parse_args([command, "--out", out])
        assert (args.spec, args.damper) == ("halfcar", None)
    actions = {
        name: {a.dest: a.help for a in sub._actions}
        for name, sub in parser._subparsers._group_actions[0].choices.items()
        if name in ("export-c", "export-fmu", "simulate")
    }
    assert (
        actions["export-c"]["damper"]
        == actions["export-fmu"]["damper"]
        == actions["simulate"]["damper"]
    )
