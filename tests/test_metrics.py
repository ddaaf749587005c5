"""Metrics: RMS/peak, settling time, ISO 2631-1 Wk weighting, Welch PSD, damper power."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import signal

from halfcar_opt.engine import metrics
from halfcar_opt.errors import UserError

# ISO 2631-1:1997 Table 3, weighting Wk (x1000) at the one-third-octave bands 0.5..80 Hz
# (band numbers -3..19; the values are the analytic weighting at the nominal centres 0.5, 0.63,
# ..., 80 Hz, rounded: test_iso_tables_are_the_analytic_weightings). Transcribed
# from the standard as reproduced in public copies; the filter parameters come from ISO 8041:2005
# Table 3 (reproduced in the Larson Davis HVM200 reference manual, Table 3.1).
ISO2631_WK_TABLE = {
    -3: 418,
    -2: 459,
    -1: 477,
    0: 482,
    1: 484,
    2: 494,
    3: 531,
    4: 631,
    5: 804,
    6: 967,
    7: 1039,
    8: 1054,
    9: 1036,
    10: 988,
    11: 902,
    12: 768,
    13: 636,
    14: 513,
    15: 405,
    16: 314,
    17: 246,
    18: 186,
    19: 132,
}


def test_rms_peak_trivial():
    assert metrics.rms([3.0, -3.0, 3.0, -3.0]) == pytest.approx(3.0)
    assert metrics.rms([1.0, 2.0, 3.0]) == pytest.approx(math.sqrt(14 / 3))
    assert metrics.peak([1.0, -4.0, 2.0]) == 4.0
    t = np.linspace(0, 1, 10001)
    assert metrics.rms(2.0 * np.sin(2 * np.pi * 5 * t[:-1])) == pytest.approx(
        math.sqrt(2), rel=1e-9
    )


def test_channel_summary():
    df = pd.DataFrame(
        {
            "t": [0.0, 0.1, 0.2, 0.3],
            "body_acc": [1.0, -1.0, 1.0, -1.0],
            "defl_front": [0.0, 0.02, 0.04, 0.02],
        }
    )
    out = metrics.channel_summary(df)
    assert list(out.index) == ["body_acc", "defl_front"]
    assert out.loc["body_acc", "rms"] == pytest.approx(1.0)
    assert out.loc["defl_front", "peak"] == pytest.approx(0.04)
    assert out.loc["defl_front", "mean"] == pytest.approx(0.02)


def test_summary_text_is_the_pandas_table():
    """The pandas-free summary of ``simulate`` prints exactly what ``DataFrame.to_string`` did."""
    rng = np.random.default_rng(3)
    cols = {
        "t": np.arange(50.0),
        "a": rng.normal(size=50) * 1e-5,
        "long_name_x": rng.normal(size=50) * 300,
    }
    cols["z"] = np.zeros(50)
    want = metrics.channel_summary(pd.DataFrame(cols)).to_string(float_format=lambda v: f"{v:.4g}")
    assert metrics.summary_text(cols) == want


@pytest.mark.parametrize("band_num", sorted(ISO2631_WK_TABLE))
def test_wk_gain_matches_iso_table(band_num):
    f = 10.0 ** (band_num / 10.0)
    assert metrics.wk_gain(f) == pytest.approx(ISO2631_WK_TABLE[band_num] / 1000.0, rel=0.02)


def test_wk_gain_shape():
    # band-limited: zero at DC, falls off beyond 100 Hz; maximum near 6.3 Hz
    f = np.logspace(-2, 3, 2001)
    g = metrics.wk_gain(f)
    assert g[0] < 1e-3
    assert f[np.argmax(g)] == pytest.approx(6.3, rel=0.2)
    assert metrics.wk_gain(400.0) < 0.003


@pytest.mark.parametrize("fs", [100.0, 1000.0])
# integer and non-integer numbers of periods in the 60 s record (the latter leak in the FFT)
@pytest.mark.parametrize("freq", [0.8, 2.0, 8.0, 31.5, 0.77, 2.013, 5.13, 16.7])
def test_weighted_rms_of_sine(fs, freq):
    t = np.arange(0.0, 60.0, 1.0 / fs)
    amp = 1.7
    acc = amp * np.sin(2 * np.pi * freq * t + 0.3)
    expected = amp / math.sqrt(2.0) * metrics.wk_gain(freq)
    assert metrics.wk_weighted_rms(t, acc) == pytest.approx(expected, rel=0.01)


@pytest.mark.parametrize("fs", [400.0, 1000.0])
def test_digital_wk_filter_matches_analog(fs):
    freqs = 10.0 ** (np.arange(-3, 20) / 10.0)
    freqs = freqs[freqs <= fs / 5]
    _, h = signal.sosfreqz(metrics.iso2631_wk_sos(fs), worN=freqs, fs=fs)
    tol = 0.02 if fs >= 1000 else 0.10
    np.testing.assert_allclose(np.abs(h), metrics.wk_gain(freqs), rtol=tol)
    b, a = metrics.iso2631_wk_filter(fs)
    _, h_ba = signal.freqz(b, a, worN=freqs, fs=fs)
    # the single (b, a) polynomial loses a little accuracy to rounding near z = 1 (0.4 Hz poles)
    np.testing.assert_allclose(np.abs(h_ba), np.abs(h), rtol=2e-3)
    # time domain: steady-state sine through sosfilt
    t = np.arange(0.0, 40.0, 1.0 / fs)
    y = signal.sosfilt(metrics.iso2631_wk_sos(fs), np.sin(2 * np.pi * 4.0 * t))
    steady = y[t > 20.0]
    assert metrics.rms(steady) == pytest.approx(metrics.wk_gain(4.0) / math.sqrt(2), rel=0.01)


def test_welch_white_noise_integrates_to_variance():
    rng = np.random.default_rng(0)
    fs = 500.0
    x = rng.normal(0.0, 0.7, 200_000)
    t = np.arange(x.size) / fs
    f, pxx = metrics.welch_psd(t, x)
    assert np.trapezoid(pxx, f) == pytest.approx(np.var(x), rel=0.02)
    # white: flat at sigma^2 / (fs/2)
    assert np.median(pxx) == pytest.approx(0.49 / (fs / 2), rel=0.05)


def test_settling_time_of_exponential_decay():
    tau, t_event = 0.3, 1.0
    t = np.arange(0.0, 5.0, 1e-3)
    x = np.where(t >= t_event, 0.05 * np.exp(-(t - t_event) / tau), 0.0)
    assert metrics.settling_time(t, x, t_event=t_event) == pytest.approx(
        tau * math.log(20), rel=1e-3
    )
    assert metrics.settling_time(t, x, t_event=t_event, band=0.05 * 0.01) == pytest.approx(
        tau * math.log(100), rel=1e-3
    )
    # still outside the band at the end of the record: nan
    short = t < 1.5
    assert math.isnan(metrics.settling_time(t[short], x[short], t_event=t_event, band=1e-4))


def test_settling_time_of_damped_oscillation_uses_last_exit():
    # x = exp(-a t) cos(w t): band crossed for the last time on the last lobe above the band
    a, w = 1.0, 2 * np.pi * 2.0
    t = np.arange(0.0, 10.0, 1e-4)
    x = np.exp(-a * t) * np.cos(w * t)
    ts = metrics.settling_time(t, x, t_event=0.0, fraction=0.05)
    after = np.abs(x[t >= ts + 1e-3])
    assert np.all(after <= 0.05 + 1e-9)
    assert np.abs(x[t >= ts - 0.01]).max() > 0.05  # it was outside just before
    assert ts <= math.log(20) / a + 1e-6  # not later than the envelope's settling time


def test_damper_power():
    force = np.array([100.0, -50.0, 0.0])
    vel = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(metrics.damper_power(force, vel), [10.0, 10.0, 0.0])
    assert metrics.mean_damper_power(force, vel) == pytest.approx(20.0 / 3)
    # a linear damper c v absorbs c <v^2>
    t = np.linspace(0, 1, 1001)[:-1]
    v = 0.2 * np.sin(2 * np.pi * 3 * t)
    assert metrics.mean_damper_power(2417.42 * v, v) == pytest.approx(2417.42 * 0.02, rel=1e-9)


def test_non_uniform_time_is_user_error():
    t = np.array([0.0, 0.1, 0.2, 0.35, 0.4])
    with pytest.raises(UserError, match="uniformly sampled"):
        metrics.wk_weighted_rms(t, np.zeros(5))


# ISO 2631-1:1997 Table 3, weighting Wd (x1000) at the one-third-octave bands 0.5..80 Hz
# (band numbers -3..19), from the same public reproductions as ISO2631_WK_TABLE, not a licensed
# copy. The 10 Hz entry was first transcribed 212; test_iso_tables_are_the_analytic_weightings
# shows every entry is the standard's analytic definition rounded, and 10 Hz is 202 (201.7).
ISO2631_WD_TABLE = {
    -3: 853,
    -2: 944,
    -1: 992,
    0: 1011,
    1: 1008,
    2: 968,
    3: 890,
    4: 776,
    5: 642,
    6: 512,
    7: 409,
    8: 323,
    9: 253,
    10: 202,
    11: 161,
    12: 125,
    13: 100,
    14: 80.0,
    15: 63.2,
    16: 49.4,
    17: 38.8,
    18: 29.5,
    19: 21.1,
}
#: Nominal (preferred) one-third-octave frequencies [Hz] of bands -3..19 (IEC 61260).
NOMINAL_THIRD_OCTAVES = (
    0.5, 0.63, 0.8, 1, 1.25, 1.6, 2, 2.5, 3.15, 4, 5, 6.3,
    8, 10, 12.5, 16, 20, 25, 31.5, 40, 50, 63, 80,
)  # fmt: skip
# The standard's parameters (ISO 8041:2005 Table 3 = ISO 2631-1:1997 Annex A, as reproduced in
# the Larson Davis HVM200 reference manual, Table 3.1), typed here independently of
# metrics.WK_PARAMS / WD_PARAMS: f1, f2, f3, f4, Q4, f5, Q5, f6, Q6 (None: no upward step).
ANNEX_A = {
    "wk": (0.4, 100.0, 12.5, 12.5, 0.63, 2.37, 0.91, 3.35, 0.91),
    "wd": (0.4, 100.0, 2.0, 2.0, 0.63, None, None, None, None),
}


def annex_a_gain(f: float, weighting: str) -> float:
    """|W(j 2 pi f)| from the Annex A section magnitudes in real arithmetic (Q1 = Q2 = 1/sqrt 2).

    |H_h| = f^2 / |f1^2 - f^2 + j sqrt2 f1 f|, |H_l| = f2^2 / |f2^2 - f^2 + j sqrt2 f2 f|,
    |H_t| = |1 + j f/f3| / |1 - (f/f4)^2 + j f/(Q4 f4)|,
    |H_s| = (f5/f6)^2 |1 - (f/f5)^2 + j f/(Q5 f5)| / |1 - (f/f6)^2 + j f/(Q6 f6)|.
    """
    f1, f2, f3, f4, q4, f5, q5, f6, q6 = ANNEX_A[weighting]
    r2 = math.sqrt(2.0)
    gain = f**2 / math.hypot(f1**2 - f**2, r2 * f1 * f)
    gain *= f2**2 / math.hypot(f2**2 - f**2, r2 * f2 * f)
    gain *= math.hypot(1.0, f / f3) / math.hypot(1.0 - (f / f4) ** 2, f / (q4 * f4))
    if f5 is not None:
        gain *= (f5 / f6) ** 2 * math.hypot(1.0 - (f / f5) ** 2, f / (q5 * f5))
        gain /= math.hypot(1.0 - (f / f6) ** 2, f / (q6 * f6))
    return gain


@pytest.mark.parametrize("weighting", ["wk", "wd"])
def test_weightings_equal_annex_a_definition(weighting):
    # the implementation (complex polynomials) against the section magnitudes typed above, at
    # the exact and nominal one-third-octave centres and far outside the band
    bands = [10.0 ** (n / 10.0) for n in range(-10, 31)]
    for f in [*bands, *NOMINAL_THIRD_OCTAVES]:
        got = abs(complex(metrics.weighting_response(f, weighting)))
        assert got == pytest.approx(annex_a_gain(f, weighting), rel=1e-12), f
    # asymptotes of the definition: Wd -> f^2/f1^2 below 0.4 Hz, -> f3/f (1/f, velocity
    # proportional: f4^2 / (f3 f)) between 2 and 100 Hz; Wk -> (f5/f6)^2 f^2/f1^2 below 0.4 Hz
    low = abs(complex(metrics.weighting_response(0.004, weighting)))
    step = (2.37 / 3.35) ** 2 if weighting == "wk" else 1.0
    assert low == pytest.approx(step * (0.004 / 0.4) ** 2, rel=1e-3)
    if weighting == "wd":
        mid = abs(complex(metrics.weighting_response(20.0, weighting)))
        assert mid == pytest.approx(2.0 / 20.0, rel=0.005)


@pytest.mark.parametrize("name", ["wk", "wd"])
def test_iso_tables_are_the_analytic_weightings(name):
    # The standard's Table 3 is its analytic definition at the nominal frequencies, x1000,
    # rounded to 3 significant figures (4 above 1000): each transcribed entry is within one unit
    # of its last digit of annex_a_gain. 212 at 10 Hz (Wd) would be 5 % off and fail.
    table = ISO2631_WK_TABLE if name == "wk" else ISO2631_WD_TABLE
    for (band, value), f in zip(sorted(table.items()), NOMINAL_THIRD_OCTAVES, strict=True):
        exact = 1000.0 * annex_a_gain(f, name)
        unit = 10.0 ** (math.floor(math.log10(value)) - (3 if value >= 1000 else 2))
        assert abs(value - exact) <= unit, (band, f, value, exact)


@pytest.mark.parametrize("band_num", sorted(ISO2631_WD_TABLE))
def test_wd_gain_matches_iso_table(band_num):
    f = 10.0 ** (band_num / 10.0)
    gain = abs(metrics.weighting_response(f, "wd"))
    assert gain == pytest.approx(ISO2631_WD_TABLE[band_num] / 1000.0, rel=0.02)


def test_vdv_mtvv_seat_on_known_signals():
    fs = 1000.0
    t = np.arange(0, 10, 1 / fs)
    a = 2.0 * np.sin(2 * np.pi * 4.0 * t)
    # VDV of A sin over T: (3 A^4 T / 8)^(1/4)
    assert metrics.vdv(t, a) == pytest.approx((3 * 2.0**4 * 10 / 8) ** 0.25, rel=1e-3)
    # a 1 s burst of amplitude 3 inside a quiet record: MTVV = its RMS, 3 / sqrt(2)
    burst = np.where((t > 4) & (t <= 5), 3.0 * np.sin(2 * np.pi * 10 * t), 0.0)
    assert metrics.mtvv(t, burst) == pytest.approx(3 / math.sqrt(2), rel=1e-3)
    # a seat that halves the floor vibration at every frequency: SEAT = 50 % (RMS and VDV)
    rng = np.random.default_rng(0)
    floor = rng.normal(size=t.size)
    assert metrics.seat_value(t, floor, 0.5 * floor) == pytest.approx(50.0, rel=1e-9)
    assert metrics.seat_value(t, floor, 0.5 * floor, "wd", "vdv") == pytest.approx(50.0, rel=1e-9)
    with pytest.raises(UserError):
        metrics.weighting_response(1.0, "wx")
