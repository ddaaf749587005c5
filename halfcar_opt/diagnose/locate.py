"""Residual analysis: where, when, at which frequencies and under which conditions the model misses.

Given measured channels, a prediction and the motion variables of the model's elements, this
module estimates each channel's noise floor (the white level of the residual's spectrum in the
top of the band, where a vehicle model's errors do not reach; for a quantised channel at least
its rounding noise q/sqrt(12)), and reports

- channels whose residual stands above that floor (excess variance ratio),
- time windows where the normalised residual power is high,
- frequency bands of the residual spectrum above the floor and the coherence with each input,
- conditioning: how much of the residual is explained by (binned) deflection, deflection
  velocity and its sign, tyre load, acceleration level and time (correlation ratio eta^2),
- classical residual tests: whiteness (autocorrelation inside +-1.96/sqrt(N)) and
  independence from the inputs (cross-correlation inside the same band).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from halfcar_opt.engine.recording import quantisation_step

#: Fraction of the Nyquist band, from the top, taken as noise only.
NOISE_BAND = (0.6, 0.95)


@dataclass
class ResidualAnalysis:
    """The residual analysis of one fit (all quantities SI; ratios dimensionless).

    ``analysed``: every channel analysed (conditioning ``channel`` indices point into it);
    ``channels``: those whose residual stands above the noise floor.
    """

    analysed: list[str]

    noise_std: dict[str, float]
    excess: dict[str, float]
    channels: list[str]
    windows: list[dict]
    window_score: tuple[np.ndarray, np.ndarray]
    bands: list[dict]
    coherence: dict[str, dict]
    peak_frequency: float
    conditioning: dict[str, dict]
    whiteness: dict[str, dict]
    input_correlation: dict[str, dict]
    spectra: dict[str, tuple[np.ndarray, np.ndarray]] = field(repr=False, default_factory=dict)

    @property
    def mean_excess(self) -> float:
        return float(np.mean(list(self.excess.values())))

    def to_json(self) -> dict:
        return {
            "channels": self.channels,
            "noise_std": self.noise_std,
            "excess_variance_ratio": self.excess,
            "time_windows": self.windows,
            "frequency_bands": self.bands,
            "coherence_with_inputs": self.coherence,
            "peak_frequency_Hz": self.peak_frequency,
            "conditioning": self.conditioning,
            "whiteness": self.whiteness,
            "input_independence": self.input_correlation,
        }


def noise_floor(r: np.ndarray, fs: float) -> float:
    """Standard deviation of the white part of residual ``r`` from its top-band PSD level."""
    f, P = signal.welch(r - r.mean(), fs=fs, nperseg=min(1024, r.size))
    band = (f >= NOISE_BAND[0] * fs / 2) & (f <= NOISE_BAND[1] * fs / 2)
    level = float(np.median(P[band])) if band.any() else float(np.median(P))
    return float(np.sqrt(max(level * fs / 2, 0.0)))


def channel_floor(r: np.ndarray, y: np.ndarray, fs: float) -> float:
    """Noise floor [channel unit] of residual ``r`` of measured channel ``y``: the white level
    (:func:`noise_floor`), at least the rounding noise ``q/sqrt(12)`` of a quantised channel
    (:func:`~halfcar_opt.engine.recording.quantisation_step`) and at least 1e-12 of its std."""
    return max(
        noise_floor(r, fs),
        quantisation_step(y) / np.sqrt(12.0),
        1e-12 * max(float(np.std(y)), 1e-300),
    )


def _window_scores(
    R: np.ndarray, sigma: np.ndarray, mask: np.ndarray, n_win: int
) -> tuple[np.ndarray, np.ndarray]:
    """Mean over channels of (residual power / noise power) in consecutive windows."""
    z = (R / sigma[:, None]) ** 2
    z[:, ~mask] = np.nan
    n = z.shape[1] // n_win
    blocks = z[:, : n * n_win].reshape(z.shape[0], n, n_win)
    with np.errstate(invalid="ignore"):
        score = np.nanmean(np.nanmean(blocks, axis=2), axis=0)
    starts = np.arange(n) * n_win
    return starts, score


def _windows(
    t: np.ndarray,
    R: np.ndarray,
    sigma: np.ndarray,
    mask: np.ndarray,
    channels: list[str],
    n_win: int,
) -> tuple[list[dict], tuple[np.ndarray, np.ndarray]]:
    starts, score = _window_scores(R, sigma, mask, n_win)
    finite = np.isfinite(score)
    if not finite.any():
        return [], (t[starts], score)
    base = float(np.nanmedian(score))
    thresh = max(2.0 * base, 1.0 + 6.0 / np.sqrt(n_win))
    hot = finite & (score > thresh)
    out = []
    i = 0
    while i < hot.size:
        if not hot[i]:
            i += 1
            continue
        j = i
        while j + 1 < hot.size and hot[j + 1]:
            j += 1
        a, b = starts[i], min(starts[j] + n_win, t.size - 1)
        seg = R[:, a:b] / sigma[:, None]
        per = np.sqrt(np.mean(seg**2, axis=1))
        top = [channels[k] for k in np.argsort(per)[::-1] if per[k] ** 2 > thresh][:3]
        out.append(
            {
                "t0": float(t[a]),
                "t1": float(t[b]),
                "score": float(np.nanmax(score[i : j + 1])),
                "channels": top,
            }
        )
        i = j + 1
    out.sort(key=lambda w: -w["score"])
    return out[:12], (t[starts], score)


def _bands(
    R: np.ndarray, sigma: np.ndarray, channels: list[str], fs: float
) -> tuple[list[dict], float, dict]:
    spectra = {}
    total = None
    for name, r, s in zip(channels, R, sigma, strict=True):
        f, P = signal.welch(r - r.mean(), fs=fs, nperseg=min(2048, r.size))
        spectra[name] = (f, P)
        floor = s**2 / (fs / 2)
        ratio = P / max(floor, 1e-300)
        total = ratio if total is None else total + ratio
    total = total / len(channels)
    edges = [f for f in 2.0 ** np.arange(-3, 12) if f < fs / 2] + [fs / 2]
    bands = []
    f = spectra[channels[0]][0]
    for lo, hi in itertools.pairwise(edges):
        sel = (f >= lo) & (f < hi)
        if sel.any():
            bands.append(
                {"f0": float(lo), "f1": float(hi), "excess": float(np.mean(total[sel]) - 1.0)}
            )
    low = f > 0.2
    peak = float(f[low][np.argmax(total[low])]) if low.any() else 1.0
    bands = [b for b in bands if b["excess"] > 1.0]
    bands.sort(key=lambda b: -b["excess"])
    return bands[:6], peak, spectra


def _coherence(
    R: np.ndarray, channels: list[str], inputs: dict[str, np.ndarray], fs: float
) -> dict:
    out = {}
    for iname, u in inputs.items():
        if np.std(u) == 0:
            continue
        best = {"channel": None, "max": 0.0, "at_Hz": 0.0}
        for name, r in zip(channels, R, strict=True):
            f, C = signal.coherence(r, u, fs=fs, nperseg=min(1024, r.size))
            k = int(np.argmax(C[1:])) + 1
            if C[k] > best["max"]:
                best = {"channel": name, "max": float(C[k]), "at_Hz": float(f[k])}
        out[iname] = best
    return out


def correlation_ratio(r: np.ndarray, x: np.ndarray, bins: int = 12) -> float:
    """eta^2: share of var(r) explained by the mean of r in quantile bins of x."""
    if np.std(x) == 0 or np.std(r) == 0:
        return 0.0
    edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
    if edges.size < 3:
        return 0.0
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    means = np.bincount(idx, weights=r, minlength=edges.size - 1)
    counts = np.bincount(idx, minlength=edges.size - 1)
    ok = counts > 0
    means[ok] /= counts[ok]
    between = float(np.sum(counts[ok] * (means[ok] - r.mean()) ** 2) / r.size)
    eta = between / float(np.var(r))
    # subtract the value expected from noise alone (bins - 1)/N
    return float(max(eta - (ok.sum() - 1) / r.size, 0.0))


def _conditioning(
    R: np.ndarray, sigma: np.ndarray, mask: np.ndarray, variables: dict[str, np.ndarray]
) -> dict:
    """Per conditioning variable: best eta^2 over channels, and the power ratio in its tails."""
    out = {}
    Z = R[:, mask] / sigma[:, None]
    for name, x in variables.items():
        xs = x[mask]
        etas = [correlation_ratio(z, xs) for z in Z]
        power = np.mean(Z**2, axis=0)
        ax = np.abs(xs - np.median(xs))
        tail = ax >= np.quantile(ax, 0.95)
        core = ax <= np.quantile(ax, 0.5)
        ratio = (
            float(np.mean(power[tail]) / max(np.mean(power[core]), 1e-300))
            if tail.any() and core.any()
            else 1.0
        )
        k = int(np.argmax(etas))
        out[name] = {"eta2": float(etas[k]), "channel": int(k), "tail_power_ratio": ratio}
    return out


def _whiteness(R: np.ndarray, mask: np.ndarray, channels: list[str], lags: int = 25) -> dict:
    out = {}
    for name, r in zip(channels, R, strict=True):
        x = r[mask] - r[mask].mean()
        x = x[: min(x.size, 20000)]
        # the first ``lags`` autocorrelations only: O(N lags), not the O(N^2) full correlation
        acf = np.array([x[: x.size - k] @ x[k:] for k in range(1, lags + 1)]) / max(
            float(x @ x), 1e-300
        )
        bound = 1.96 / np.sqrt(x.size)
        out[name] = {
            "fraction_outside": float(np.mean(np.abs(acf) > bound)),
            "lag1": float(acf[0]),
            "white": bool(np.mean(np.abs(acf) > bound) <= 0.1),
        }
    return out


def _input_correlation(
    R: np.ndarray,
    mask: np.ndarray,
    channels: list[str],
    inputs: dict[str, np.ndarray],
    lags: int = 50,
) -> dict:
    out = {}
    for iname, u in inputs.items():
        us = u[mask] - u[mask].mean()
        if not np.any(us):
            continue
        worst = {"channel": None, "max_abs_rho": 0.0, "lag": 0}
        for name, r in zip(channels, R, strict=True):
            x = r[mask] - r[mask].mean()
            denom = np.sqrt(np.sum(x**2) * np.sum(us**2))
            if denom == 0:
                continue
            for lag in range(-lags, lags + 1, 2):
                a = x[max(lag, 0) : x.size + min(lag, 0)]
                b = us[max(-lag, 0) : us.size + min(-lag, 0)]
                rho = float(np.sum(a * b) / denom)
                if abs(rho) > abs(worst["max_abs_rho"]):
                    worst = {"channel": name, "max_abs_rho": rho, "lag": lag}
        worst["independent"] = bool(abs(worst["max_abs_rho"]) < 1.96 / np.sqrt(mask.sum()) * 3)
        out[iname] = worst
    return out


def locate(
    t: np.ndarray,
    Y: np.ndarray,
    Yhat: np.ndarray,
    channels: list[str],
    mask: np.ndarray,
    inputs: dict[str, np.ndarray],
    variables: dict[str, np.ndarray],
    window_s: float = 0.5,
) -> ResidualAnalysis:
    """Analyse the residual ``Y - Yhat`` on ``mask`` (see module docstring)."""
    fs = 1.0 / float(t[1] - t[0])
    R = Y - Yhat
    R = np.where(mask[None, :], R, 0.0)
    first = int(np.argmax(mask))
    Rm = R[:, first:]
    sigma = np.array([channel_floor(r, y, fs) for r, y in zip(Rm, Y, strict=True)])
    var = R[:, mask].var(axis=1)
    excess = {c: float(v / s**2 - 1.0) for c, v, s in zip(channels, var, sigma, strict=True)}
    located = [c for c in sorted(excess, key=lambda c: -excess[c]) if excess[c] > 0.5]
    n_win = max(round(window_s * fs), 16)
    windows, score = _windows(t, R, sigma, mask, channels, n_win)
    bands, peak, spectra = _bands(Rm, sigma, channels, fs)
    return ResidualAnalysis(
        analysed=list(channels),
        noise_std=dict(zip(channels, sigma.tolist(), strict=True)),
        excess=excess,
        channels=located,
        windows=windows,
        window_score=score,
        bands=bands,
        coherence=_coherence(Rm, channels, {k: v[first:] for k, v in inputs.items()}, fs),
        peak_frequency=peak,
        conditioning=_conditioning(R, sigma, mask, variables),
        whiteness=_whiteness(R, mask, channels),
        input_correlation=_input_correlation(R, mask, channels, inputs),
        spectra=spectra,
    )
