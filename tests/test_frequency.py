"""Frequency response from the linearisation (issue 12, step 4): against the quarter car's
equations written out here, and against the steady state of a time simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from halfcar_opt.engine.dampers import LinearDamper, load_law
from halfcar_opt.engine.frequency import frequency_response, steady_state_ratio
from halfcar_opt.engine.model import load_model
from tests.test_optimal_force import _cli

MODEL = load_model("quartercar")
P = MODEL.param_defaults
C = 2417.42


def _by_hand(f: float) -> dict[str, complex]:
    """Body acceleration, deflection (compression +) and tyre force per metre of road."""
    v = dict(zip(MODEL.param_names, P, strict=True))
    M, Mw, k, kt = v["M"], v["M_w"], v["k"], v["k_t"]
    s = 2j * math.pi * f
    K = np.array([[M * s**2 + C * s + k, -(C * s + k)], [-(C * s + k), Mw * s**2 + C * s + k + kt]])
    yb, yw = np.linalg.solve(K, np.array([0.0, kt]))
    return {"body_acc": s**2 * yb, "defl": yw - yb, "tyre_force": kt * (1 - yw)}


def test_linearised_response_is_the_quarter_car_equations():
    f = np.array([0.3, 1.2, 1.5, 4.0, 10.9, 30.0])
    H = frequency_response(MODEL, P, LinearDamper(C), "road", ["body_acc", "defl", "tyre_force"], f)
    for k, fk in enumerate(f):
        ref = _by_hand(fk)
        for i, name in enumerate(("body_acc", "defl", "tyre_force")):
            assert abs(H[i, k] - ref[name]) <= 1e-9 * abs(ref[name])


@pytest.mark.parametrize("f", [0.8, 1.5, 9.0])
def test_transmissibility_is_the_simulated_steady_state(f):
    law = load_law("linear")
    H = frequency_response(MODEL, P, law, "road", ["body_disp", "body_acc"], np.array([f]))[:, 0]
    simulated = steady_state_ratio(MODEL, P, law, "road", ["body_disp", "body_acc"], f)
    for h, sim in zip(H, simulated, strict=True):
        assert abs(sim - h) <= 1e-4 * abs(h)  # measured 1e-8 .. 1e-7


def test_cli_frequency(tmp_path, capsys):
    assert (
        _cli(
            [
                "study",
                "frequency",
                "--spec",
                "fullcar",
                "--input",
                "road_fl",
                "--outputs",
                "body_acc,roll_acc",
                "--freqs",
                "0.5:20:50",
                "--out",
                str(tmp_path / "f.csv"),
                "--plot",
                str(tmp_path / "f.png"),
            ]
        )
        == 0
    )
    assert (tmp_path / "f.png").exists()
    assert _cli(["study", "frequency", "--spec", "quartercar", "--input", "floor"]) == 2
    assert _cli(["study", "frequency", "--spec", "quartercar", "--freqs", "0:10:5"]) == 2
    assert "no input 'floor'" in capsys.readouterr().err


HALF = load_model("halfcar")


@pytest.mark.parametrize("f", [1.0, 2.7, 9.0])
def test_road_response_with_the_rear_delay_is_the_simulated_steady_state(f):
    """One road profile under both axles, the rear a wheelbase / speed later: the linearised
    response against an RK4 run on a sinusoidal road (the engine's road excitation, not the
    phasor formula)."""
    from halfcar_opt.engine.frequency import road_response

    p, law, outs = HALF.param_defaults, load_law("linear"), ["body_disp", "pitch", "defl_rear"]
    H = road_response(HALF, p, law, outs, np.array([f]), 15.0)[:, 0]
    simulated = steady_state_ratio(HALF, p, law, "", outs, f, speed=15.0)
    for h, sim in zip(H, simulated, strict=True):
        assert abs(sim - h) <= 1e-4 * abs(h)  # measured 5e-9 .. 2e-7
    # the delay matters: without it (both axles in phase) the pitch would be another number
    front = frequency_response(HALF, p, law, "road_front", ["pitch"], np.array([f]))[0, 0]
    rear = frequency_response(HALF, p, law, "road_rear", ["pitch"], np.array([f]))[0, 0]
    assert abs(H[1] - (front + rear)) > 0.05 * abs(H[1])
    tau = 2.3 / 15.0  # l_1 + l_2 over the speed
    assert H[1] == pytest.approx(front + rear * np.exp(-2j * math.pi * f * tau), rel=1e-12)


def test_cli_frequency_road_profile(tmp_path, capsys):
    args = ["study", "frequency", "--spec", "halfcar", "--speed", "15", "--outputs", "pitch"]
    assert (
        _cli([*args, "--freqs", "0.5:5:20", "--check", "1.2", "--json", str(tmp_path / "f.json")])
        == 0
    )
    out = capsys.readouterr().out
    assert "road profile at 15 m/s" in out
    capsys.readouterr()
    seat = ["study", "frequency", "--spec", "seat", "--speed", "15"]
    assert _cli([*seat, "--damper", "none"]) == 2  # a seat has no road input
    assert "no road input" in capsys.readouterr().err
    assert _cli(seat) == 2  # and its seat damper needs a law (no car damper assumed)
    assert "seat_damper" in capsys.readouterr().err


# -- two correlated tracks (the full car on an ISO 8608 road) ---------------------------------
FULL = load_model("fullcar")
TWO_TRACK_OUTPUTS = ["body_acc", "roll_acc", "defl_fl", "defl_rr"]


def _iso(seed: int, band: tuple[float, float] = (0.05, 2.0)):
    """A band-limited ISO road (0.05..2 cycles/m: at 10 m/s, 0.5..20 Hz) for exact RK4 runs."""
    from halfcar_opt.engine.roads import ISO8608Road

    return ISO8608Road("C", seed, band=band, components=40, fade_in=10.0)


def _responses(f: np.ndarray, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Each track's linearised response (len(outputs), len(f)) per m, left and right."""
    from halfcar_opt.engine.frequency import road_response

    law, p = load_law("linear"), FULL.param_defaults
    return tuple(
        road_response(FULL, p, law, TWO_TRACK_OUTPUTS, f, speed, side=side)
        for side in ("left", "right")
    )


def _realised(road, HL: np.ndarray, HR: np.ndarray) -> np.ndarray:
    """Per harmonic of ``road`` and its right track: the output phasors (len(outputs), N) of the
    linearisation, from each track's response at the harmonics' frequencies."""
    from halfcar_opt.engine.tracks import track_of

    right = track_of(road, "right", 1.5)
    assert np.allclose(right.frequencies, road.frequencies)
    left_phasor = road.amplitudes * np.exp(1j * road.phases)
    right_phasor = right.amplitudes * np.exp(1j * right.phases)
    return HL * left_phasor + HR * right_phasor


def test_each_track_response_is_the_simulated_two_track_run():
    """The full car on two coherent ISO tracks (linear dampers): after the fade-in, the RK4 run
    equals the sum over harmonics of each track's linearised response, sample by sample."""
    from halfcar_opt.engine.excitation import RoadExcitation
    from halfcar_opt.engine.integrators import Simulator
    from halfcar_opt.engine.system import ClosedLoop

    speed, road = 10.0, _iso(3)
    f = road.frequencies * speed
    Y = _realised(road, *_responses(f, speed))
    t = np.arange(0, 20.0 + 1e-9, 1e-3)
    p = FULL.param_defaults
    run = Simulator(ClosedLoop(FULL, load_law("linear")), RoadExcitation(FULL, road, p), t, "rk4")
    result = run.run(p, speed, check_range=False)
    late = t >= 10.0  # fade-in over the first 10 m (1 s) and 9 s of settling
    for i, name in enumerate(TWO_TRACK_OUTPUTS):
        predicted = np.imag(Y[i][:, None] * np.exp(2j * np.pi * f[:, None] * t[late])).sum(axis=0)
        sim = result.channel(name)[late]
        err = np.sqrt(np.mean((sim - predicted) ** 2)) / np.sqrt(np.mean(predicted**2))
        assert err < 1e-4, (name, err)
    assert np.std(result.channel("roll_acc")[late]) > 0.1 * np.std(result.channel("body_acc")[late])


def test_two_track_psd_is_the_mean_over_random_right_tracks():
    """The output PSD on two tracks integrated over the road's sub-bands equals the variance of
    the realisations averaged over 600 seeds (the right track's phases are random): the coherence
    enters as it should; a single track (coherence 1) or independent tracks (0) would not.  The
    band 0.02..0.6 cycles/m is where the coherence falls from 0.9 to 0.1 (track width 1.5 m)."""
    from halfcar_opt.engine.frequency import road_response, two_track_psd

    speed, law, p = 10.0, load_law("linear"), FULL.param_defaults
    band = (0.02, 0.6)
    road = _iso(0, band)
    edges = np.geomspace(*road.band, road.frequencies.size + 1)
    df = np.diff(edges) * speed  # sub-band widths in Hz around the harmonics
    S = two_track_psd(FULL, p, law, TWO_TRACK_OUTPUTS, road.frequencies * speed, speed, road)
    expected = (S * df).sum(axis=1)
    f = road.frequencies * speed
    HL, HR = _responses(f, speed)
    samples = np.array(
        [(np.abs(_realised(_iso(k, band), HL, HR)) ** 2 / 2).sum(axis=1) for k in range(600)]
    )
    mean, sem = samples.mean(axis=0), samples.std(axis=0) / np.sqrt(len(samples))
    assert np.all(np.abs(mean - expected) <= 4 * sem + 1e-12 * expected), (mean, expected, sem)
    G = road.psd(road.frequencies) / speed * df
    roll = TWO_TRACK_OUTPUTS.index("roll_acc")
    one_track = (G * np.abs(HL + HR) ** 2).sum(axis=1)
    independent = (G * (np.abs(HL) ** 2 + np.abs(HR) ** 2)).sum(axis=1)
    for wrong in (one_track, independent):
        assert abs(wrong[roll] - mean[roll]) > 10 * sem[roll]
    # a half car (one track) has no right wheels: its PSD is G |H|^2 of the single-track response
    half = load_model("halfcar")
    ph = half.param_defaults
    Hh = road_response(half, ph, law, ["body_acc"], f, speed)
    Sh = two_track_psd(half, ph, law, ["body_acc"], f, speed, road)
    assert np.allclose(Sh, road.psd(road.frequencies) / speed * np.abs(Hh) ** 2, rtol=1e-12)


def test_cli_two_track_rms(tmp_path, capsys):
    """study frequency --road: the expected RMS on two coherent tracks (the PSD over the road's
    sub-bands), written to the JSON; a road that is not random, or no --speed, is exit 2."""
    import json

    from halfcar_opt.engine.frequency import two_track_psd
    from halfcar_opt.engine.roads import parse_road

    out = tmp_path / "f.json"
    args = ["study", "frequency", "--spec", "fullcar", "--outputs", "body_acc,roll_acc"]
    assert _cli([*args, "--speed", "20", "--road", "iso8608:C", "--json", str(out)]) == 0
    assert "expected RMS" in capsys.readouterr().out
    rms = {o: v for o, v, _ in json.loads(out.read_text())["rms"]}
    road = parse_road("iso8608:C")
    edges = np.geomspace(*road.band, road.frequencies.size + 1)
    S = two_track_psd(
        FULL,
        FULL.param_defaults,
        load_law("linear"),
        ["roll_acc"],
        road.frequencies * 20,
        20.0,
        road,
    )
    assert rms["roll_acc"] == pytest.approx(np.sqrt(S[0] @ (np.diff(edges) * 20)), rel=1e-12)
    assert _cli([*args, "--speed", "20", "--road", "bump"]) == 2
    assert _cli([*args, "--road", "iso8608:C"]) == 2
