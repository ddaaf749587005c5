"""Ride and handling metrics of sampled channels: RMS, peaks, settling, ISO 2631-1 Wk, PSDs, power.

Signals are uniformly sampled numpy arrays in SI units; ``t`` is time [s].
ISO 2631-1 Wk weighting parameters are those of ISO 2631-1:1997 Annex A / ISO 8041:2005 Table 3.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from halfcar_opt.errors import UserError

if TYPE_CHECKING:
    import pandas as pd

#: Wk (vertical, seated) parameters: band limits f1, f2 [Hz] (Q = 1/sqrt 2), a-v transition f3, f4
#: [Hz], Q4, upward step f5, f6 [Hz], Q5, Q6. Gain K = 1.
WK_PARAMS = {
    "f1": 0.4,
    "f2": 100.0,
    "f3": 12.5,
    "f4": 12.5,
    "Q4": 0.63,
    "f5": 2.37,
    "Q5": 0.91,
    "f6": 3.35,
    "Q6": 0.91,
}
#: ISO 2631-1:1997 Table A.2 (ISO 8041): W_d, horizontal seat and whole-body x/y (a-v transition
#: at 2 Hz, no upward step).
WD_PARAMS = {"f1": 0.4, "f2": 100.0, "f3": 2.0, "f4": 2.0, "Q4": 0.63}
WEIGHTING_PARAMS = {"wk": WK_PARAMS, "wd": WD_PARAMS}
_Q_BAND = 1.0 / math.sqrt(2.0)
#: Integration time of the running RMS for MTVV [s] (ISO 2631-1 §6.3.1).
MTVV_TAU = 1.0


def rms(x: Any) -> float:
    """Root mean square of x (same unit as x)."""
    a = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(a**2)))


def peak(x: Any) -> float:
    """Largest magnitude max |x| (same unit as x)."""
    return float(np.max(np.abs(np.asarray(x, dtype=float))))


def channel_stats(columns: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """Per channel (every key except 't'): rms, peak (max |x|) and mean, in the channel's unit."""
    return {
        c: {"rms": rms(x), "peak": peak(x), "mean": float(np.mean(x))}
        for c, x in columns.items()
        if c != "t"
    }


def channel_summary(df: pd.DataFrame) -> pd.DataFrame:
    """:func:`channel_stats` of the columns of ``df`` as a table indexed by channel."""
    import pandas as pd  # lazy: about 0.4 s of every command's start-up

    rows = channel_stats({c: df[c] for c in df.columns})
    return pd.DataFrame.from_dict(rows, orient="index", columns=["rms", "peak", "mean"])


def summary_text(columns: Mapping[str, Any], digits: int = 4) -> str:
    """:func:`channel_stats` as a plain-text table (names left, ``digits`` significant digits).

    The layout of ``DataFrame.to_string``, without importing pandas (the start-up of
    ``simulate``).
    """
    rows = channel_stats(columns)
    heads = ["rms", "peak", "mean"]
    cells = {n: [f"{r[h]:.{digits}g}" for h in heads] for n, r in rows.items()}
    name_w = max((len(n) for n in rows), default=0)
    widths = [max([len(h)] + [len(c[i]) for c in cells.values()]) for i, h in enumerate(heads)]
    lines = [" " * name_w + "".join(f" {h:>{w}}" for h, w in zip(heads, widths, strict=True))]
    lines += [
        f"{n:<{name_w}}" + "".join(f" {v:>{w}}" for v, w in zip(c, widths, strict=True))
        for n, c in cells.items()
    ]
    return "\n".join(lines)


def sample_rate(t: Any) -> float:
    """Sampling frequency [Hz] of a uniform time vector t [s]; UserError if t is not uniform."""
    ta = np.asarray(t, dtype=float)
    if ta.ndim != 1 or ta.size < 2:
        raise UserError(f"time column 't' needs at least 2 samples, got shape {ta.shape}")
    dt = np.diff(ta)
    step = float(np.median(dt))
    if not step > 0 or np.max(np.abs(dt - step)) > 1e-6 * step + 1e-12:
        i = int(np.argmax(np.abs(dt - step)))
        raise UserError(
            f"time column 't' must be uniformly sampled and increasing: step {dt[i]} s "
            f"at sample {i + 1} differs from the median step {step} s"
        )
    return 1.0 / step


def settling_time(
    t: Any, x: Any, *, t_event: float, band: float | None = None, fraction: float = 0.05
) -> float:
    """Time [s] after t_event from which |x| stays inside ``band`` until the end of the record.

    band defaults to ``fraction * max|x|`` over t >= t_event. x must settle towards zero (pass the
    deviation from the final value otherwise). The exit time is linearly interpolated between
    samples. Returns 0 if |x| never leaves the band after t_event, nan if it is still outside the
    band at the last sample (it never settles within the record).
    """
    ta = np.asarray(t, dtype=float)
    xa = np.abs(np.asarray(x, dtype=float))
    after = ta >= t_event
    if not np.any(after):
        raise UserError(
            f"settling_time: t_event = {t_event} s is after the end of the record ({ta[-1]} s)"
        )
    ts, xs = ta[after], xa[after]
    if band is None:
        band = fraction * float(np.max(xs))
    outside = np.flatnonzero(xs > band)
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last == xs.size - 1:
        return math.nan
    x0, x1 = xs[last], xs[last + 1]
    t_cross = ts[last] + (x0 - band) / (x0 - x1) * (ts[last + 1] - ts[last])
    return float(t_cross - t_event)


def _analog_sections(p: dict[str, float]) -> list[tuple[list[float], list[float]]]:
    """An ISO 2631-1 weighting as (numerator, denominator) polynomials in s, one per section."""
    w = {k: 2.0 * math.pi * v for k, v in p.items() if k.startswith("f")}
    sections = [
        ([1.0, 0.0, 0.0], [1.0, w["f1"] / _Q_BAND, w["f1"] ** 2]),  # high pass 0.4 Hz
        ([w["f2"] ** 2], [1.0, w["f2"] / _Q_BAND, w["f2"] ** 2]),  # low pass 100 Hz
        (
            [w["f4"] ** 2 / w["f3"], w["f4"] ** 2],  # a-v transition
            [1.0, w["f4"] / p["Q4"], w["f4"] ** 2],
        ),
    ]
    if "f5" in p:  # upward step (Wk)
        sections.append(
            ([1.0, w["f5"] / p["Q5"], w["f5"] ** 2], [1.0, w["f6"] / p["Q6"], w["f6"] ** 2])
        )
    return sections


def _wk_analog_sections() -> list[tuple[list[float], list[float]]]:
    """Wk as (numerator, denominator) polynomials in s, highest power first, one per section."""
    return _analog_sections(WK_PARAMS)


def weighting_response(f: Any, weighting: str = "wk") -> np.ndarray:
    """Complex analytic ISO 2631-1 weighting ``wk`` or ``wd`` at frequencies f [Hz]."""
    if weighting not in WEIGHTING_PARAMS:
        raise UserError(
            f"weighting must be one of {', '.join(WEIGHTING_PARAMS)}, got {weighting!r}"
        )
    s = 2j * np.pi * np.asarray(f, dtype=float)
    h = np.ones_like(s)
    for num, den in _analog_sections(WEIGHTING_PARAMS[weighting]):
        h = h * np.polyval(num, s) / np.polyval(den, s)
    return h


def weighted(t: Any, acc: Any, weighting: str = "wk") -> np.ndarray:
    """Weighted acceleration [m/s^2] (``wk`` or ``wd``), exact analog weighting on the FFT."""
    fs = sample_rate(t)
    a = np.asarray(acc, dtype=float)
    spectrum = np.fft.rfft(a - np.mean(a))
    f = np.fft.rfftfreq(a.size, d=1.0 / fs)
    return np.fft.irfft(spectrum * weighting_response(f, weighting), n=a.size)


def vdv(t: Any, a_w: Any) -> float:
    """Vibration dose value (integral of a_w^4 dt)^(1/4) [m/s^1.75] of a weighted record (ISO 2631-1 §6.3.2)."""
    dt = 1.0 / sample_rate(t)
    return float(np.sum(np.asarray(a_w, dtype=float) ** 4) * dt) ** 0.25


def mtvv(t: Any, a_w: Any, tau: float = MTVV_TAU) -> float:
    """Maximum transient vibration value [m/s^2]: the largest running RMS over tau s (§6.3.1)."""
    fs = sample_rate(t)
    n = max(1, round(tau * fs))
    sq = np.asarray(a_w, dtype=float) ** 2
    if sq.size < n:
        raise UserError(f"MTVV needs a record of at least {tau:g} s, got {sq.size / fs:.3g} s")
    window = np.convolve(sq, np.ones(n), mode="valid") / n
    return float(np.sqrt(np.max(window)))


def seat_value(
    t: Any, floor_acc: Any, seat_acc: Any, weighting: str = "wk", kind: str = "rms"
) -> float:
    """SEAT [%]: weighted seat over weighted floor vibration, by RMS or VDV (Griffin)."""
    if kind not in ("rms", "vdv"):
        raise UserError(f"SEAT kind must be rms or vdv, got {kind!r}")
    seat, floor = weighted(t, seat_acc, weighting), weighted(t, floor_acc, weighting)
    if kind == "rms":
        return 100.0 * rms(seat) / rms(floor)
    return 100.0 * vdv(t, seat) / vdv(t, floor)


def wk_response(f: Any) -> np.ndarray:
    """Complex analytic Wk(j 2 pi f) at frequencies f [Hz] (ISO 2631-1 Annex A)."""
    return weighting_response(f, "wk")


def wk_gain(f: Any) -> np.ndarray:
    """Analytic |Wk(j 2 pi f)| [-] at frequencies f [Hz]."""
    return np.abs(wk_response(f))


def iso2631_wk_sos(fs: float) -> np.ndarray:
    """Wk as digital second-order sections at sampling rate fs [Hz] (bilinear, prewarped).

    Each analog section is mapped by the bilinear transform prewarped at its own characteristic
    frequency (0.4, 100, 12.5, sqrt(f5 f6) Hz), so each matches the analog response exactly there.
    A section whose frequency is at or above 0.45 fs (the 100 Hz low pass for fs <= 222 Hz) is
    prewarped at 0.45 fs instead. See docs/metrics.md for the measured error against the analog
    curve; ``wk_weighted`` applies the exact analog gain in the frequency domain instead.
    """
    from scipy import signal

    if not (math.isfinite(fs) and fs > 0):
        raise UserError(f"sampling frequency must be > 0 Hz, got {fs!r}")
    p = WK_PARAMS
    warp_hz = [p["f1"], p["f2"], p["f4"], math.sqrt(p["f5"] * p["f6"])]
    sos = []
    for (num, den), fw in zip(_wk_analog_sections(), warp_hz, strict=True):
        fw = min(fw, 0.45 * fs)
        b, a = signal.bilinear(num, den, fs=_prewarp_rate(fw, fs))
        sos.append(signal.tf2sos(b, a))
    return np.vstack(sos)


def _prewarp_rate(f_warp: float, fs: float) -> float:
    """Equivalent 'fs' for scipy.signal.bilinear so the map is exact at f_warp [Hz]."""
    w = 2.0 * math.pi * f_warp
    return w / (2.0 * math.tan(w / (2.0 * fs)))


def iso2631_wk_filter(fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Wk as a single digital transfer function (b, a) at sampling rate fs [Hz].

    The 8th-order (b, a) form is ill-conditioned at high fs (the 0.4 Hz poles crowd z = 1); prefer
    ``iso2631_wk_sos`` with ``scipy.signal.sosfilt`` for filtering.
    """
    from scipy import signal

    return signal.sos2tf(iso2631_wk_sos(fs))


def wk_weighted(t: Any, acc: Any) -> np.ndarray:
    """Wk-weighted acceleration [m/s^2]: the exact analog Wk applied to the signal's FFT.

    The record is treated as one period (no padding); the mean is removed first (Wk(0) = 0).
    Exact at every frequency up to fs/2, for any fs; the end discontinuity leaks slightly.
    """
    return weighted(t, acc, "wk")


def wk_weighted_rms(t: Any, acc: Any) -> float:
    """ISO 2631-1 frequency-weighted RMS a_w [m/s^2] of vertical body acceleration acc [m/s^2]."""
    return rms(wk_weighted(t, acc))


def welch_psd(t: Any, x: Any, nperseg: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One-sided PSD (f [Hz], Pxx [unit^2/Hz]) by Welch (Hann, 50 % overlap, linear detrend off).

    Default segment length: the largest power of two <= N/4 (about 7 averaged segments), at
    least 16 samples, so the estimate averages out while resolving fs/nperseg.
    """
    from scipy import signal

    fs = sample_rate(t)
    xa = np.asarray(x, dtype=float)
    if xa.size < 16:
        raise UserError(f"welch_psd: need at least 16 samples, got {xa.size}")
    if nperseg is None:
        nperseg = max(16, 2 ** math.floor(math.log2(xa.size / 4)))
    nperseg = min(int(nperseg), xa.size)
    return signal.welch(
        xa,
        fs=fs,
        window="hann",
        nperseg=nperseg,
        noverlap=nperseg // 2,
        detrend="constant",
        scaling="density",
    )


def damper_power(force: Any, velocity: Any) -> np.ndarray:
    """Instantaneous power absorbed by a damper, F_D v [W] (force [N], deflection velocity [m/s])."""
    return np.asarray(force, dtype=float) * np.asarray(velocity, dtype=float)


def mean_damper_power(force: Any, velocity: Any) -> float:
    """Mean absorbed damper power [W] over the record (uniform sampling assumed)."""
    return float(np.mean(damper_power(force, velocity)))
