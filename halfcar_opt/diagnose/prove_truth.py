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

Laws of a *different form* from the candidates (scored as the word they belong to):

- Stribeck friction (``coulomb_friction``): ``(F_c + (F_s - F_c) exp(-(v/v_s)^2)) tanh(v/v_eps)``
  when ``Fs > 0``;
- LuGre friction (``coulomb_friction``): bristle state ``z' = v - s0 |v| z / g(v)``,
  ``g = F_c + (F_s - F_c) exp(-(v/v_s)^2)``, force ``s0 z + s1 z'`` when ``lugre_s0 > 0`` (replaces
  the tanh law);
- Bouc-Wen hysteresis (``hysteresis``): ``F' = (F_bw/x_bw) (v - (b |v| |F| F + g v F^2) / F_bw^2)``
  (exponent 2, ``b = g = 1/2``) when ``F_bw > 0``;
- a piecewise-linear spring (``progressive_spring``): ``k_pw`` added beyond ``|d| > d_pw``;
- a smoothed stop (``bump_stop``): ``k_ss w log(1 + exp((d - gap_ss) / w))`` in compression
  (less its tiny value at the static position).

Free play (``free_play``): ``play_rear`` [m] is the half-width of a clearance in series with the
rear damper, a play operator with an internal state: the damper's stroke follows the suspension
deflection only once the clearance is taken up (the damper carries no force inside it).  The
state is the offset ``e = d - s`` between deflection and stroke, ``e' = v`` inside the clearance
and ``0`` once engaged in the direction of motion, projected onto ``[-b, b]`` after every step.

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
    "Fs": 0.0,
    "vs": 0.01,
    "lugre_s0": 0.0,
    "lugre_s1": 0.0,
    "F_bw": 0.0,
    "x_bw": 0.002,
    "k_pw": 0.0,
    "d_pw": 0.02,
    "k_ss": 0.0,
    "gap_ss": 0.035,
    "w_ss": 0.003,
    "play_rear": 0.0,
}
#: Effect parameters of the whole car (not per corner).
GLOBAL_KEYS = ("m_e", "k_e", "c_e", "l_e", "play_rear")
#: State vector layout of :func:`_rhs`.
STATES = (
    "yc", "th", "yf", "yr", "vc", "vt", "vf", "vr", "ye", "ve",
    "Fm_f", "Fm_r", "Fh_f", "Fh_r", "E_f", "E_r", "z_f", "z_r", "Fbw_f", "Fbw_r", "play_r",
)  # fmt: skip
N_STATES = len(STATES)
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


def _softplus(x: ca.SX) -> ca.SX:
    """``log(1 + exp(x))`` without overflow."""
    return ca.fmax(x, 0.0) + ca.log1p(ca.exp(-ca.fabs(x)))


def _friction(P: dict[str, float], c: str, v: ca.SX, z: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Dry friction force [N] of corner ``c`` at rate ``v`` and the LuGre bristle rate ``z'``."""
    Fc, Fs, vs = P[f"Fc_{c}"], P[f"Fs_{c}"], P[f"vs_{c}"]
    s0 = P[f"lugre_s0_{c}"]
    g = Fc + (Fs - Fc) * ca.exp(-((v / vs) ** 2)) if Fs > 0 else Fc
    if s0 > 0:  # LuGre: bristle deflection z [m]
        zdot = v - s0 * ca.fabs(v) * z / g
        return s0 * z + P[f"lugre_s1_{c}"] * zdot, zdot
    return g * ca.tanh(v / P[f"veps_{c}"]), ca.SX(0)


def _rhs(x: ca.SX, w: ca.SX, wd: ca.SX, P: dict[str, float]) -> tuple[ca.SX, dict]:
    """State derivative of one record (numeric parameters, so switched-off effects vanish).

    x: the states of :data:`STATES`; w, wd: road (front, rear) heights [m] and rates [m/s].
    Equilibrium coordinates: gravity and the static preloads cancel; nonlinear elements are
    written about the static position.
    """
    X = {name: x[i] for i, name in enumerate(STATES)}
    yc, th, yf, yr, vc, vt, vf, vr, ye, ve = (x[i] for i in range(10))
    l1, l2 = P["l_1"], P["l_2"]
    d = {"f": yf - (yc + l1 * th), "r": yr - (yc - l2 * th)}
    v = {"f": vf - (vc + l1 * vt), "r": vr - (vc - l2 * vt)}
    wheel = {"f": (yf, vf, w[0], wd[0]), "r": (yr, vr, w[1], wd[1])}
    _, _, Tf, Tr = _static_loads(P)
    static_tyre = {"f": Tf, "r": Tr}
    susp, tyre, dots = {}, {}, {name: ca.SX(0) for name in STATES[10:]}
    for c in CORNER:
        dc, vc_ = d[c], v[c]
        spring = (
            P[f"k_{c}"] * dc
            + P[f"k3_{c}"] * dc**3
            + P[f"k_bs_{c}"] * ca.fmax(dc - P[f"gap_{c}"], 0.0)
            + P[f"k_pw_{c}"]
            * (ca.fmax(dc - P[f"d_pw_{c}"], 0.0) + ca.fmin(dc + P[f"d_pw_{c}"], 0.0))
        )
        if P[f"k_ss_{c}"] > 0:
            w_ss = P[f"w_ss_{c}"]
            g_ss = P[f"gap_ss_{c}"]  # zero force at the static position
            spring += (
                P[f"k_ss_{c}"] * w_ss * (_softplus((dc - g_ss) / w_ss) - _softplus(-g_ss / w_ss))
            )
        c0 = P[f"c_{c}"] * ca.exp(-P[f"beta_{c}"] * X[f"E_{c}"])
        # free play in series with the damper: the stroke moves only once the clearance is taken up
        vd = vc_
        if c == "r" and P["play_rear"] > 0:
            e, b = X["play_r"], P["play_rear"]
            engaged = ca.logic_or(ca.logic_and(e >= b, vc_ > 0), ca.logic_and(e <= -b, vc_ < 0))
            vd = ca.if_else(engaged, vc_, 0.0)
            dots["play_r"] = vc_ - vd
        c_lin = c0 * (1.0 + P[f"asym_{c}"] * (vd < 0))
        if P[f"k_m_{c}"] > 0:  # Maxwell element: F' = k_m (v - F/c)
            fd = X[f"Fm_{c}"]
            dots[f"Fm_{c}"] = P[f"k_m_{c}"] * (vd - X[f"Fm_{c}"] / c0)
        else:
            fd = c_lin * vd + P[f"c2_{c}"] * vd * ca.fabs(vd)
        fric, dots[f"z_{c}"] = _friction(P, c, vc_, X[f"z_{c}"])
        if P[f"F_h_{c}"] > 0:
            Fh = X[f"Fh_{c}"]
            dots[f"Fh_{c}"] = (
                P[f"sigma_h_{c}"] * vc_ * (1 - Fh / P[f"F_h_{c}"] * ca.tanh(vc_ / 1e-3))
            )
        if P[f"F_bw_{c}"] > 0:  # Bouc-Wen, exponent 2, beta = gamma = 1/2
            F, Fb = X[f"Fbw_{c}"], P[f"F_bw_{c}"]
            dots[f"Fbw_{c}"] = (Fb / P[f"x_bw_{c}"]) * (
                vc_ - (0.5 * ca.fabs(vc_) * ca.fabs(F) * F + 0.5 * vc_ * F**2) / Fb**2
            )
        if P[f"beta_{c}"] > 0:
            dots[f"E_{c}"] = fd * vd
        susp[c] = spring + fd + fric + X[f"Fh_{c}"] + X[f"Fbw_{c}"]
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
        vc, vt, vf, vr, acc_c, acc_t, acc_f, acc_r, *eng, *(dots[n] for n in STATES[10:])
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
        if key in GLOBAL_KEYS:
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

    Classical RK4 at ``oversample`` steps per sample (more for a stiff top mount); road heights linearly interpolated, road
    rates from the samples' central differences (CasADi SX evaluates the hand-written equations).
    """
    P = _case_params(case)
    fs = 1.0 / (t[1] - t[0])
    # a stiff Maxwell element (a nearly rigid top mount) relaxes at k_m / c: keep h k_m / c <= 1
    relax = max(P[f"k_m_{c}"] / P[f"c_{c}"] if P[f"k_m_{c}"] > 0 else 0.0 for c in CORNER)
    oversample = max(oversample, int(np.ceil(relax / fs)))
    h = 1.0 / (fs * oversample)
    x, w, wd = ca.SX.sym("x", N_STATES), ca.SX.sym("w", 2), ca.SX.sym("wd", 2)
    xdot, chan = _rhs(x, w, wd, P)
    f = ca.Function("truth_rhs", [x, w, wd], [xdot])
    g = ca.Function("truth_channels", [x, w, wd], [chan])
    w0, wm, w1 = ca.SX.sym("w0", 2), ca.SX.sym("wm", 2), ca.SX.sym("w1", 2)
    d0, dm, d1 = ca.SX.sym("d0", 2), ca.SX.sym("dm", 2), ca.SX.sym("d1", 2)
    k1 = f(x, w0, d0)
    k2 = f(x + h / 2 * k1, wm, dm)
    k3 = f(x + h / 2 * k2, wm, dm)
    k4 = f(x + h * k3, w1, d1)
    x_new = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if P["play_rear"] > 0:  # the play operator: the offset never leaves the clearance
        i, b = STATES.index("play_r"), P["play_rear"]
        x_new = ca.vertcat(x_new[:i], ca.fmin(ca.fmax(x_new[i], -b), b), x_new[i + 1 :])
    step = ca.Function("truth_step", [x, w0, wm, w1, d0, dm, d1], [x_new])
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
    x0 = np.zeros(N_STATES)
    X = np.array(roll(x0, wf[:, :-1], wmid, wf[:, 1:], df[:, :-1], dmid, df[:, 1:]))
    X = np.column_stack([x0, X])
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
