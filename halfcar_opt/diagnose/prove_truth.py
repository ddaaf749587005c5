"""An independent half-car rig simulator with switchable left-out physics, for ``prove``.

Nothing here comes from the spec, the derivation or the generated code: the equations are written
by hand from docs/conventions.md §1 in coordinates measured from static equilibrium, and integrated with
a fixed-step classical Runge-Kutta at ``oversample`` steps per output sample (NumPy, vectorised
over a batch of records).  Every effect of docs/conventions.md §3 is a switch with its own parameters:

- ``coulomb_friction``: ``F_c tanh(v / 2 mm/s)`` in each damper,
- ``bump_stop``: ``k_bs (d - gap)`` beyond a compression gap (an elastomer stop),
- ``tyre_liftoff``: the total tyre force (static load plus dynamic) cannot become negative,
- ``mount_compliance``: a top-mount spring ``k_m`` in series with each damper (Maxwell element),
- ``asymmetric_damping``: rebound damping ``(1 + a) c``, compression ``c``,
- ``progressive_spring``: ``k d + k3 d^3`` about the design (static) position,
- ``tyre_damping``: ``c_t (w' - y_wheel')`` in each tyre,
- ``hysteresis``: a Dahl element ``F' = sigma v (1 - F/F_h tanh(v / 1 mm/s))`` in each damper,
- ``unmodelled_mode``: an engine mass ``m_e`` on mounts ``k_e, c_e`` at ``l_e`` ahead of the CG,
  carved out of the sprung mass and inertia,
- ``time_varying_damping``: damper fade with dissipated energy, ``c = c_0 exp(-beta E)``,
- ``sensor_delay`` and ``sensor_offset``: applied to the sampled channels (delay by interpolation
  of the fine trajectory; bias and gain),
- ``parameter_error``: a parameter off its nominal value, no extra physics; ``none``: nothing.

Outside the catalogue (to test the sparse-regression fallback): ``c2`` adds quadratic damping
``c2 v|v|`` [N s^2/m^2] to each damper.

Sensor noise is white Gaussian per channel (accelerometers, LVDTs); the road inputs are measured
by the rig's actuator LVDTs with their own noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

G = 9.81
#: Nominal half-car (docs/conventions.md §1, seed values) with the linear damper of Table 1.
NOMINAL = {
    "M": 835.0,
    "I": 1102.2,
    "M_w": 50.0,
    "k_f": 52250.0,
    "k_r": 52250.0,
    "k_t": 120000.0,
    "c_f": 2417.42,
    "c_r": 2417.42,
    "l_1": 1.1,
    "l_2": 1.2,
}
#: Measured channels of a rig record (docs/conventions.md §2) and their sensor noise standard deviation.
NOISE = {
    "road_front": 2e-5,
    "road_rear": 2e-5,
    "body_acc_front": 0.015,
    "body_acc_rear": 0.015,
    "wheel_acc_front": 0.05,
    "wheel_acc_rear": 0.05,
    "defl_front": 5e-5,
    "defl_rear": 5e-5,
}
CHANNELS = tuple(c for c in NOISE if not c.startswith("road"))
#: Effect parameters: zero (or neutral) when the effect is off.
EFFECT_DEFAULTS = {
    "Fc": 0.0,
    "veps": 0.002,
    "k_bs": 0.0,
    "gap": 1.0,
    "liftoff": 0.0,
    "k_m": 0.0,
    "asym": 0.0,
    "k3": 0.0,
    "c_t": 0.0,
    "F_h": 0.0,
    "sigma_h": 1e5,
    "m_e": 0.0,
    "k_e": 1.0,
    "c_e": 0.0,
    "l_e": 0.0,
    "beta": 0.0,
    "c2": 0.0,
}
CORNER = ("f", "r")


@dataclass
class TruthCase:
    """One record's truth: physical parameters, effect parameters (per corner where relevant)."""

    effect: str
    params: dict[str, float] = field(default_factory=lambda: dict(NOMINAL))
    effect_params: dict[str, float] = field(default_factory=dict)
    corners: tuple[str, ...] = CORNER
    delay: dict[str, float] = field(default_factory=dict)
    bias: dict[str, float] = field(default_factory=dict)
    gain: dict[str, float] = field(default_factory=dict)
    note: str = ""

    def value(self, key: str, corner: str) -> float:
        if corner not in self.corners:
            return EFFECT_DEFAULTS[key] if key != "liftoff" else 0.0
        return self.effect_params.get(key, EFFECT_DEFAULTS[key])


def _static_loads(P: dict[str, float]) -> tuple[float, float, float, float]:
    """Static suspension (front, rear) and tyre (front, rear) forces [N], engine included."""
    L = P["l_1"] + P["l_2"]
    Mb = P["M"] - P["m_e"]
    # engine at l_e ahead of the reference point, rest of the body at the reference point
    Sf = G * (Mb * P["l_2"] + P["m_e"] * (P["l_2"] + P["l_e"])) / L
    Sr = G * (Mb * P["l_1"] + P["m_e"] * (P["l_1"] - P["l_e"])) / L
    return Sf, Sr, Sf + P["M_w"] * G, Sr + P["M_w"] * G


def _rhs(x: ca.SX, w: ca.SX, wd: ca.SX, P: dict[str, float]) -> tuple[ca.SX, dict]:
    """State derivative of one record (numeric parameters, so switched-off effects vanish).

    x = [yc, th, yf, yr, their rates, ye, ye', Fm_f, Fm_r, Fh_f, Fh_r, E_f, E_r]; w, wd: road
    (front, rear) heights [m] and rates [m/s].  Equilibrium coordinates: gravity and the static
    preloads cancel; nonlinear elements are written about the static position.
    """
    yc, th, yf, yr, vc, vt, vf, vr, ye, ve = (x[i] for i in range(10))
    l1, l2 = P["l_1"], P["l_2"]
    d = {"f": yf - (yc + l1 * th), "r": yr - (yc - l2 * th)}
    v = {"f": vf - (vc + l1 * vt), "r": vr - (vc - l2 * vt)}
    Fm = {"f": x[10], "r": x[11]}
    Fh = {"f": x[12], "r": x[13]}
    E = {"f": x[14], "r": x[15]}
    wheel = {"f": (yf, vf, w[0], wd[0]), "r": (yr, vr, w[1], wd[1])}
    _, _, Tf, Tr = _static_loads(P)
    static_tyre = {"f": Tf, "r": Tr}
    susp, tyre, dots = {}, {}, {}
    for c in CORNER:
        dc, vc_ = d[c], v[c]
        spring = (
            P[f"k_{c}"] * dc
            + P[f"k3_{c}"] * dc**3
            + P[f"k_bs_{c}"] * ca.fmax(dc - P[f"gap_{c}"], 0.0)
        )
        c0 = P[f"c_{c}"] * ca.exp(-P[f"beta_{c}"] * E[c])
        c_lin = c0 * (1.0 + P[f"asym_{c}"] * (vc_ < 0))
        if P[f"k_m_{c}"] > 0:  # Maxwell element: F' = k_m (v - F/c)
            fd = Fm[c]
            dots[f"Fm_{c}"] = P[f"k_m_{c}"] * (vc_ - Fm[c] / c0)
        else:
            fd = c_lin * vc_ + P[f"c2_{c}"] * vc_ * ca.fabs(vc_)
            dots[f"Fm_{c}"] = ca.SX(0)
        fric = P[f"Fc_{c}"] * ca.tanh(vc_ / P[f"veps_{c}"])
        if P[f"F_h_{c}"] > 0:
            dots[f"Fh_{c}"] = (
                P[f"sigma_h_{c}"] * vc_ * (1 - Fh[c] / P[f"F_h_{c}"] * ca.tanh(vc_ / 1e-3))
            )
        else:
            dots[f"Fh_{c}"] = ca.SX(0)
        dots[f"E_{c}"] = fd * vc_ if P[f"beta_{c}"] > 0 else ca.SX(0)
        susp[c] = spring + fd + fric + Fh[c]
        y, vy, wc, wdc = wheel[c]
        ft = P["k_t"] * (wc - y) + P[f"c_t_{c}"] * (wdc - vy)
        tyre[c] = ca.fmax(ft, -static_tyre[c]) if P[f"liftoff_{c}"] > 0 else ft
    Mb = P["M"] - P["m_e"]
    Ib = P["I"] - P["m_e"] * P["l_e"] ** 2
    if P["m_e"] > 0:  # engine on mounts at l_e: mount force on the engine, positive up
        fe = -P["k_e"] * (ye - (yc + P["l_e"] * th)) - P["c_e"] * (ve - (vc + P["l_e"] * vt))
        eng = [ve, fe / P["m_e"]]
    else:
        fe = 0.0
        eng = [ca.SX(0), ca.SX(0)]
    acc_c = (susp["f"] + susp["r"] - fe) / Mb
    acc_t = (l1 * susp["f"] - l2 * susp["r"] - P["l_e"] * fe) / Ib
    acc_f = (tyre["f"] - susp["f"]) / P["M_w"]
    acc_r = (tyre["r"] - susp["r"]) / P["M_w"]
    xdot = ca.vertcat(
        vc,
        vt,
        vf,
        vr,
        acc_c,
        acc_t,
        acc_f,
        acc_r,
        *eng,
        dots["Fm_f"],
        dots["Fm_r"],
        dots["Fh_f"],
        dots["Fh_r"],
        dots["E_f"],
        dots["E_r"],
    )
    channels = ca.vertcat(
        acc_c + l1 * acc_t, acc_c - l2 * acc_t, acc_f, acc_r, d["f"], d["r"], tyre["f"], tyre["r"]
    )
    return xdot, channels


FINE_CHANNELS = (
    "body_acc_front",
    "body_acc_rear",
    "wheel_acc_front",
    "wheel_acc_rear",
    "defl_front",
    "defl_rear",
    "tyre_force_front",
    "tyre_force_rear",
)


def _case_params(case: TruthCase) -> dict[str, float]:
    P = dict(case.params)
    for key in EFFECT_DEFAULTS:
        if key in ("m_e", "k_e", "c_e", "l_e"):
            P[key] = case.effect_params.get(key, EFFECT_DEFAULTS[key])
            continue
        for corner in CORNER:
            P[f"{key}_{corner}"] = case.value(key, corner)
    return P


def simulate_truth(
    case: TruthCase,
    t: np.ndarray,
    road_front: np.ndarray,
    road_rear: np.ndarray,
    oversample: int = 8,
) -> dict[str, np.ndarray]:
    """Noise-free channels on the uniform grid ``t`` [s] for one case, from rest at equilibrium.

    Classical RK4 at ``oversample`` steps per sample; road heights linearly interpolated, road
    rates from the samples' central differences (CasADi SX evaluates the hand-written equations).
    """
    P = _case_params(case)
    fs = 1.0 / (t[1] - t[0])
    h = 1.0 / (fs * oversample)
    x, w, wd = ca.SX.sym("x", 16), ca.SX.sym("w", 2), ca.SX.sym("wd", 2)
    xdot, chan = _rhs(x, w, wd, P)
    f = ca.Function("truth_rhs", [x, w, wd], [xdot])
    g = ca.Function("truth_channels", [x, w, wd], [chan])
    w0, wm, w1 = ca.SX.sym("w0", 2), ca.SX.sym("wm", 2), ca.SX.sym("w1", 2)
    d0, dm, d1 = ca.SX.sym("d0", 2), ca.SX.sym("dm", 2), ca.SX.sym("d1", 2)
    k1 = f(x, w0, d0)
    k2 = f(x + h / 2 * k1, wm, dm)
    k3 = f(x + h / 2 * k2, wm, dm)
    k4 = f(x + h * k3, w1, d1)
    step = ca.Function(
        "truth_step", [x, w0, wm, w1, d0, dm, d1], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)]
    )
    n_fine = (t.size - 1) * oversample + 1
    tf = t[0] + np.arange(n_fine) * h
    tm = tf[:-1] + h / 2
    W = np.stack([road_front, road_rear])
    Wd = np.gradient(W, t, axis=1)
    wf = np.stack([np.interp(tf, t, r) for r in W])
    wmid = np.stack([np.interp(tm, t, r) for r in W])
    df = np.stack([np.interp(tf, t, r) for r in Wd])
    dmid = np.stack([np.interp(tm, t, r) for r in Wd])
    roll = step.mapaccum("truth_roll", n_fine - 1)
    X = np.array(roll(np.zeros(16), wf[:, :-1], wmid, wf[:, 1:], df[:, :-1], dmid, df[:, 1:]))
    X = np.column_stack([np.zeros(16), X])
    C = np.array(g.map(n_fine)(X, wf, df))
    out = {}
    for i, name in enumerate(FINE_CHANNELS):
        out[name] = np.interp(t - case.delay.get(name, 0.0), tf, C[i])
    return out


# -- rig inputs ------------------------------------------------------------------------------
def rig_road(
    duration: float, fs: float, rng: np.random.Generator, wheelbase: float = 2.3
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
    """Rig displacement inputs [m] with events: random-road segments, bumps, potholes, a heave sweep.

    Returns t, road_front, road_rear and the list of events (kind, t0, t1).  Road segments are
    driven at a speed (the rear input is the front one delayed by wheelbase / speed); rig
    segments (sweep, pitch) move the actuators directly.
    """
    t = np.arange(round(duration * fs)) / fs
    front = np.zeros_like(t)
    rear = np.zeros_like(t)
    events = []
    kinds = [
        "random",
        "bump",
        "sweep",
        "pothole",
        "random",
        "heave",
        "bump",
        "pitch",
        "random",
        "pothole",
    ]
    seg = duration / (len(kinds) + 1)
    for i, kind in enumerate(kinds):
        t0 = 0.5 + i * seg
        sel = (t >= t0) & (t < t0 + seg)
        tt = t[sel] - t0
        speed = rng.uniform(8, 20)
        delay = wheelbase / speed
        taper = np.clip(np.minimum(tt, seg - tt) / 0.3, 0, 1)
        if kind == "random":
            # band-limited random road (0.5-15 Hz temporal), ~ISO 8608 class B-C rms
            n = tt.size
            spec = np.fft.rfft(rng.standard_normal(n))
            fr = np.fft.rfftfreq(n, 1 / fs)
            spec *= ((fr > 0.5) & (fr < 15)) / np.maximum(fr, 0.5)
            base = np.fft.irfft(spec, n)
            base *= rng.uniform(0.006, 0.010) / max(np.std(base), 1e-12)
            ff = base * taper
            rr = np.interp(tt - delay, tt, base, left=0.0) * taper
        elif kind in ("bump", "pothole"):
            h = rng.uniform(0.035, 0.05) * (1 if kind == "bump" else -1)
            length = rng.uniform(0.4, 0.7)
            dur = length / speed
            ff, rr = (
                np.where((x > 0) & (x < dur), 0.5 * h * (1 - np.cos(2 * np.pi * x / dur)), 0.0)
                for x in (tt - 0.3, tt - 0.3 - delay)
            )
        elif kind == "sweep":
            f0, f1 = 0.5, 12.0
            ph = 2 * np.pi * (f0 * tt + (f1 - f0) * tt**2 / (2 * seg))
            amp = 0.002 * taper
            ff, rr = amp * np.sin(ph), amp * np.sin(ph + 0.5)
        elif kind == "heave":
            ff = rr = rng.uniform(0.04, 0.055) * np.sin(2 * np.pi * 1.2 * tt) * taper
        else:  # pitch
            a = rng.uniform(0.025, 0.035) * np.sin(2 * np.pi * 1.5 * tt) * taper
            ff, rr = a, -a
        front[sel] += ff
        rear[sel] += rr
        events.append({"kind": kind, "t0": float(t0), "t1": float(t0 + seg)})
    return t, front, rear, events


def measure(
    clean: dict[str, np.ndarray], case: TruthCase, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Sampled channels with sensor gain, bias and white noise."""
    out = {}
    for name, y in clean.items():
        if name not in NOISE:
            continue
        out[name] = (
            case.gain.get(name, 1.0) * y
            + case.bias.get(name, 0.0)
            + NOISE[name] * rng.standard_normal(y.size)
        )
    return out
