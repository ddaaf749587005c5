"""The catalogue of left-out physics (docs/conventions.md §3) as augmentations of a spec.

Each candidate takes the *baseline* spec data (damper ports already closed with a fitted law, see
:func:`baseline_spec`) and a :class:`Context` (baseline fit values, deflection statistics of its
elements, the frequency band the residual points to) and returns an :class:`Augmentation`: new
elements, coordinates, bodies or inputs written into the spec (derived and code-generated like
any spec, including elements with first-order internal states: series top mount, Dahl
hysteresis), or measurement terms (bias, gain, delay) for sensor effects, plus the
added parameters to fit with their start values and scales.

Element effects act at every element of the relevant type (each damper, each spring, each
tyre) with their own parameters, so an effect at one corner fits as a near-zero value elsewhere.

:data:`REGISTRY` is the one catalogue: per effect its §3 word, the element type it acts on, its
builder, its evidence rule (the residual signature that points to it, in the spec's element
names) and its truth switch in ``prove``'s independent simulator.  Adding an effect is one
builder, one evidence rule and one :class:`Effect` entry here, plus its tests.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from derive.limits import MAX_MODEL_NAME_CHARS
from halfcar_opt.diagnose.fitting import FreeParam, MeasurementTerm
from halfcar_opt.diagnose.locate import ResidualAnalysis
from halfcar_opt.engine.dampers import DamperLaw, LinearDamper, PolynomialDamper
from halfcar_opt.engine.specedit import add_parameter, clone, two_point_elements
from halfcar_opt.errors import UserError

DRIFT_INPUT = "drift_time"
#: Bounds tied to the data's resolution (the sample interval dt), not to an integration step:
#: the smallest mount time constant c/k_m, in samples (corner frequency 1/(2 pi dt) = fs/2pi, the
#: top of the band a record resolves; a stiffer mount is the damper itself to the data).
MOUNT_TAU_MIN = 1.0
#: The smallest Dahl deflection scale d_h, as the travel of this many samples at the element's
#: rms rate: a loop that builds up faster is a force step to the record (dry friction, its own
#: candidate); it also keeps the state's rate |v|/d_h * h <= 0.1 |v|/v_rms at any step h <= dt/2.
DAHL_MIN_SAMPLES = 5.0
#: Free-play contact time constant c/k_contact in samples: as rigid as RK4 stays stable at the
#: coarsest step a candidate gets (h <= dt/2, pipeline.MIN_SUBSTEPS: h/taup <= 2 < 2.78).
PLAY_TAU = 0.25
#: Smoothing velocity of the friction candidates (tanh of dry friction, Dahl's tanh) as a share
#: of the element rate's std.  A rule from the record's resolution (half a sample of the rms
#: deceleration) was tried and measured: the same F_c at 1 kHz and 200 Hz on the stage, but on the
#: damper rig with a 1000 kg guess F_c fell to 118.6 N (truth 150 N; 133.3 N with this share),
#: see docs/diagnose.md.
SMOOTHING_SHARE = 0.02


def smoothing_velocity(s: ElementStats) -> float:
    """The friction smoothing velocity [m/s] of an element: :data:`SMOOTHING_SHARE` of its
    rate's std."""
    return max(SMOOTHING_SHARE * s.v_std, 1e-12)


@dataclass
class ElementStats:
    """An element's motion in the baseline fit: deflection about equilibrium and its rate (SI)."""

    d0: float
    d_std: float
    d_max: float
    d_min: float
    v_std: float
    force_scale: float


@dataclass
class Context:
    """What candidates need from the baseline: fitted values, element statistics, the residual."""

    values: dict[str, float]
    elements: dict[str, ElementStats]
    channels: list[str]
    channel_std: dict[str, float]
    duration: float
    #: the record's sample interval [s]: candidate bounds tied to the data's resolution use it,
    #: never the integration step (which follows each candidate's own stiffness, :mod:`.pipeline`)
    sample_interval: float
    peak_frequency: float
    heaviest_body: str


@dataclass
class Augmentation:
    """A candidate model: spec data, measurement terms, parameters to fit."""

    effect: str
    data: dict[str, Any]
    free: list[FreeParam]
    measurement: list[MeasurementTerm] = field(default_factory=list)
    where: list[str] = field(default_factory=list)
    derived_values: Callable[[dict[str, float]], dict[str, float]] | None = None


def baseline_spec(data: dict[str, Any], law: DamperLaw | None) -> tuple[dict[str, Any], list[str]]:
    """Close every damper port with ``law`` written as a spec force with a fitted coefficient.

    A linear law becomes ``c_<port>*v`` (parameter ``c_<port>`` [N s/m]); a polynomial law
    ``g_<port>*P(v)`` with a gain ``g_<port>`` (1 = the law as given).  Returns the new data and
    the names of the added parameters.
    """
    out = clone(data)
    added = []
    for name, e in out.get("elements", {}).items():
        is_port = e.get("port", e.get("type") == "damper" and "force" not in e)
        if not is_port or e.get("type") != "damper":
            continue
        if law is None:
            raise UserError(
                f"the spec's damper port '{name}' needs a damper law: give --damper "
                "(linear, paper or a law file)"
            )
        if isinstance(law, LinearDamper):
            pname = f"c_{name}"
            add_parameter(
                out,
                pname,
                law.c,
                "N*s/m",
                f"damping coefficient of {name} ({law.name})",
                (0.0, 50.0 * law.c + 1.0),
            )
            e["force"] = f"{pname}*v"
        elif isinstance(law, PolynomialDamper):
            pname = f"g_{name}"
            add_parameter(
                out, pname, 1.0, "1", f"force gain of {name}'s law '{law.name}'", (0.0, 10.0)
            )
            terms = " + ".join(
                f"({c!r})*v^{len(law.coefficients) - 1 - i}" for i, c in enumerate(law.coefficients)
            )
            e["force"] = f"{pname}*({terms})"
        else:
            raise UserError(
                f"diagnose supports linear and polynomial damper laws; '{law.name}' is "
                f"of type {law.type}"
            )
        e.pop("port", None)
        added.append(pname)
    return out, added


def name_model(data: dict[str, Any], suffix: str) -> None:
    """Rename the model ``<name>_<suffix>``, the name shortened to fit the spec reader's limit
    (a user's ``mass_spring_damper`` becomes ``mass_spring_damp_coulomb``)."""
    head = str(data["model"]["name"])[: max(MAX_MODEL_NAME_CHARS - len(suffix) - 1, 1)]
    data["model"]["name"] = f"{head.rstrip('_')}_{suffix}"


def _damper_coefficient(data: dict[str, Any], element: str) -> str | None:
    """The parameter name c of a damper whose force is ``c*v`` (else None)."""
    force = str(data["elements"][element].get("force", "")).replace(" ", "")
    if force.endswith("*v") and force[:-2].isidentifier() and force[:-2] in data["parameters"]:
        return force[:-2]
    return None


def add_parallel(
    data: dict[str, Any], element: str, new: str, force: str, etype: str | None = None
) -> None:
    e = data["elements"][element]
    data["elements"][new] = {
        "type": etype or e["type"],
        "top": e["top"],
        "bottom": e["bottom"],
        "force": force,
        "description": f"diagnose candidate at {element}",
    }


def _targets(base: dict[str, Any], ctx: Context, etype: str) -> list[str]:
    """The elements of type ``etype`` an effect acts on: those of the baseline (not the elements
    an effect accepted in an earlier diagnosis round added in parallel)."""
    return [e for e in two_point_elements(base, etype) if e in ctx.elements]


def _static_deflection(data: dict[str, Any], element: str, s: ElementStats) -> None:
    """The fixed parameter ``d0_<element>`` [m], shared by the spring effects (added once)."""
    if f"d0_{element}" not in data.get("parameters", {}):
        add_parameter(data, f"d0_{element}", s.d0, "m", f"static deflection of {element} (fixed)")


def coulomb_friction(base: dict[str, Any], ctx: Context) -> Augmentation:
    """Dry friction ``F_c tanh(v/v_eps)`` in parallel with each damper."""
    data, free, where = clone(base), [], []
    for e in _targets(base, ctx, "damper"):
        s = ctx.elements[e]
        add_parameter(data, f"Fc_{e}", 0.0, "N", f"Coulomb friction force at {e}")
        add_parameter(
            data,
            f"veps_{e}",
            smoothing_velocity(s),
            "m/s",
            "friction smoothing velocity (fixed)",
        )
        add_parallel(data, e, f"friction_{e}", f"Fc_{e}*tanh(v/veps_{e})")
        free.append(FreeParam(f"Fc_{e}", 0.02 * s.force_scale, 0.1 * s.force_scale, 0.0))
        where.append(e)
    name_model(data, "coulomb")
    return Augmentation("coulomb_friction", data, free, where=where)


def asymmetric_damping(base: dict[str, Any], ctx: Context) -> Augmentation:
    """Extra compression damping ``dc max(v, 0)`` (negative: rebound stiffer) at each damper."""
    data, free, where = clone(base), [], []
    for e in _targets(base, ctx, "damper"):
        s = ctx.elements[e]
        c_eq = s.force_scale / max(s.v_std, 1e-12)
        add_parameter(data, f"dc_{e}", 0.0, "N*s/m", f"compression minus rebound damping at {e}")
        add_parallel(data, e, f"asym_{e}", f"dc_{e}*max(v, 0)")
        free.append(FreeParam(f"dc_{e}", 0.0, 0.2 * c_eq, -0.95 * c_eq, 10 * c_eq))
        where.append(e)
    name_model(data, "asym")
    return Augmentation("asymmetric_damping", data, free, where=where)


def progressive_spring(base: dict[str, Any], ctx: Context) -> Augmentation:
    """A cubic term ``k3 (d - d0)^3`` about the static deflection ``d0`` at each spring."""
    data, free, where = clone(base), [], []
    for e in _targets(base, ctx, "spring"):
        s = ctx.elements[e]
        k_eq = s.force_scale / max(s.d_std, 1e-12)
        reach = max(abs(s.d_max), abs(s.d_min), 1e-12)
        add_parameter(data, f"k3_{e}", 0.0, "N/m^3", f"cubic stiffness of {e}")
        _static_deflection(data, e, s)
        add_parallel(data, e, f"cubic_{e}", f"k3_{e}*(d - d0_{e})^3")
        free.append(FreeParam(f"k3_{e}", 0.0, 0.2 * k_eq / reach**2, -0.5 * k_eq / reach**2))
        where.append(e)
    name_model(data, "cubic")
    return Augmentation("progressive_spring", data, free, where=where)


def bump_stop(base: dict[str, Any], ctx: Context) -> Augmentation:
    """Travel limiters: ``k_b`` beyond a compression gap and an extension gap at each spring."""
    data, free, where = clone(base), [], []
    for e in _targets(base, ctx, "spring"):
        s = ctx.elements[e]
        k_eq = s.force_scale / max(s.d_std, 1e-12)
        gc, ge = 0.7 * max(s.d_max, 1e-9), 0.7 * max(-s.d_min, 1e-9)
        add_parameter(data, f"kb_{e}", 0.0, "N/m", f"travel limiter stiffness at {e}")
        add_parameter(data, f"gc_{e}", gc, "m", "compression gap from static")
        add_parameter(data, f"ge_{e}", ge, "m", "extension gap from static")
        _static_deflection(data, e, s)
        add_parallel(
            data,
            e,
            f"stop_{e}",
            f"kb_{e}*max(d - d0_{e} - gc_{e}, 0) + kb_{e}*min(d - d0_{e} + ge_{e}, 0)",
        )
        free += [
            FreeParam(f"kb_{e}", 0.2 * k_eq, 0.5 * k_eq, 0.0, 200 * k_eq),
            FreeParam(f"gc_{e}", gc, 0.2 * gc, 0.2 * gc, 3 * gc),
            FreeParam(f"ge_{e}", ge, 0.2 * ge, 0.2 * ge, 3 * ge),
        ]
        where.append(e)
    name_model(data, "stop")
    return Augmentation("bump_stop", data, free, where=where)


def tyre_liftoff(base: dict[str, Any], ctx: Context) -> Augmentation:
    """Unilateral contact: each tyre's force ``max(F, 0)`` (the spec's tyre forces are absolute)."""
    data = clone(base)
    where = _targets(base, ctx, "tyre")
    for e in where:
        data["elements"][e]["force"] = f"max({data['elements'][e]['force']}, 0)"
    name_model(data, "liftoff")
    return Augmentation("tyre_liftoff", data, [], where=where)


def tyre_damping(base: dict[str, Any], ctx: Context) -> Augmentation:
    """Viscous tyre damping ``c_t v`` in parallel with each tyre (uses the road rates)."""
    data, free, where = clone(base), [], []
    for e in _targets(base, ctx, "tyre"):
        s = ctx.elements[e]
        c_eq = s.force_scale / max(s.v_std, 1e-12)
        add_parameter(data, f"ct_{e}", 0.0, "N*s/m", f"tyre damping at {e}")
        add_parallel(data, e, f"damping_{e}", f"ct_{e}*v")
        free.append(FreeParam(f"ct_{e}", 0.01 * c_eq, 0.05 * c_eq, 0.0))
        where.append(e)
    name_model(data, "tyredamp")
    return Augmentation("tyre_damping", data, free, where=where)


def mount_compliance(base: dict[str, Any], ctx: Context) -> Augmentation:
    """A spring in series with each linear damper (Maxwell element): ``F' = (c v - F)/tau``.

    The damper's force becomes its internal state ``F`` (a spec ``states`` entry); ``tau = c/k_m``
    [s] is fitted (the mount stiffness ``k_m`` is reported).  Needs dampers of the form ``c*v``.
    """
    data, free, where = clone(base), [], []
    dt = ctx.sample_interval
    for e in _targets(base, ctx, "damper"):
        c_name = _damper_coefficient(base, e)
        if c_name is None:
            continue
        tau = f"taum_{e}"
        add_parameter(data, tau, 1.5 * dt, "s", f"mount time constant c/k_m at {e}")
        entry = data["elements"][e]
        entry["force"] = "F"
        entry["states"] = {
            "F": {
                "rate": f"({c_name}*v - F)/{tau}",
                "unit": "N",
                "description": "force through the damper and its series mount",
            }
        }
        free.append(FreeParam(tau, 1.5 * dt, 1.5 * dt, MOUNT_TAU_MIN * dt, 0.5))
        where.append(e)
    if not where:
        raise UserError("mount_compliance needs a damper of the form c*v")
    name_model(data, "mount")

    def derived(values: dict[str, float]) -> dict[str, float]:
        return {
            f"km_{e}": values[c] / values[f"taum_{e}"]
            for e in where
            if (c := _damper_coefficient(base, e)) in values and f"taum_{e}" in values
        }

    return Augmentation("mount_compliance", data, free, where=where, derived_values=derived)


def free_play(base: dict[str, Any], ctx: Context) -> Augmentation:
    """Free play of half-width ``gp`` [m] in series with each linear damper (backlash in its eye).

    The damper's stroke follows the deflection only once the clearance is taken up.  The internal
    state ``e`` [m] is the rod's position in the clearance (0: centred, the start); the contact
    is a stiff spring in series with the damper, time constant ``taup = c/k_contact`` fixed at
    :data:`PLAY_TAU` sample intervals (as rigid as RK4 stays stable at any step ``h <= dt/2``)::

        e' = v - dz(e)/taup,   F = c dz(e)/taup,   dz(e) = max(e - gp, 0) + min(e + gp, 0)

    With ``gp = 0`` this is the damper itself (lagged by ``taup``).  Needs dampers ``c*v``.
    """
    data, free, where = clone(base), [], []
    for e in _targets(base, ctx, "damper"):
        c_name = _damper_coefficient(base, e)
        if c_name is None:
            continue
        s = ctx.elements[e]
        gp, tau = f"gp_{e}", f"taup_{e}"
        reach = max(s.d_std, 1e-12)
        add_parameter(
            data, gp, 0.05 * reach, "m", f"free play (half-width of the clearance) at {e}"
        )
        add_parameter(
            data, tau, PLAY_TAU * ctx.sample_interval, "s", f"contact time constant at {e} (fixed)"
        )
        dz = f"(max(e - {gp}, 0) + min(e + {gp}, 0))"
        entry = data["elements"][e]
        entry["force"] = f"{c_name}*{dz}/{tau}"
        entry["states"] = {
            "e": {
                "rate": f"v - {dz}/{tau}",
                "unit": "m",
                "description": "position of the damper rod in its clearance (0: centred)",
            }
        }
        free.append(FreeParam(gp, 0.05 * reach, 0.1 * reach, 0.0, 3 * reach))
        where.append(e)
    if not where:
        raise UserError("free_play needs a damper of the form c*v")
    name_model(data, "play")
    return Augmentation("free_play", data, free, where=where)


def hysteresis(base: dict[str, Any], ctx: Context) -> Augmentation:
    """A Dahl element in parallel with each damper: ``F = F_h w``, ``w' = v/d_h (1 - w tanh(v/v_e))``
    (``w`` a spec ``states`` entry of the new element)."""
    data, free, where = clone(base), [], []
    for e in _targets(base, ctx, "damper"):
        s = ctx.elements[e]
        fh, dh, ve = f"Fh_{e}", f"dh_{e}", f"vh_{e}"
        dh_min = DAHL_MIN_SAMPLES * ctx.sample_interval * s.v_std
        dh0 = max(0.2 * s.d_std, 3 * dh_min)
        add_parameter(data, fh, 0.0, "N", f"Dahl hysteresis force at {e}")
        add_parameter(data, dh, dh0, "m", f"Dahl deflection scale at {e}")
        add_parameter(
            data,
            ve,
            smoothing_velocity(s),
            "m/s",
            "Dahl smoothing velocity (fixed)",
        )
        add_parallel(data, e, f"dahl_{e}", f"{fh}*w")
        data["elements"][f"dahl_{e}"]["states"] = {
            "w": {
                "rate": f"v/{dh}*(1 - w*tanh(v/{ve}))",
                "unit": "1",
                "description": "Dahl state (force / F_h)",
            }
        }
        free += [
            FreeParam(fh, 0.02 * s.force_scale, 0.1 * s.force_scale, 0.0),
            FreeParam(dh, dh0, dh0, dh_min, 10 * s.d_std + dh0),
        ]
        where.append(e)
    name_model(data, "dahl")
    return Augmentation("hysteresis", data, free, where=where)


def unmodelled_mode(base: dict[str, Any], ctx: Context) -> Augmentation:
    """An extra mass on a spring-damper mount on the heaviest body (engine, seat, cab).

    The body's mass becomes ``M - m_x`` (and its inertia ``I - m_x l_x^2``) so that the total
    stays the spec's; ``l_x`` places the mount along the body when the body pitches.
    """
    data = clone(base)
    body = data["bodies"][ctx.heaviest_body]
    scale_m = ctx.values.get(str(body["mass"]), 1.0)
    f0 = ctx.peak_frequency
    m0 = 0.05 * scale_m
    k0 = m0 * (2 * np.pi * f0) ** 2
    c0 = 2 * 0.2 * np.sqrt(k0 * m0)
    add_parameter(data, "m_x", m0, "kg", "extra mass on mounts")
    add_parameter(data, "k_x", k0, "N/m", "mount stiffness of the extra mass")
    add_parameter(data, "c_x", c0, "N*s/m", "mount damping of the extra mass")
    free = [
        FreeParam("m_x", m0, 0.5 * m0, 0.002 * scale_m, 0.5 * scale_m),
        FreeParam("k_x", k0, 0.5 * k0, 0.01 * k0, 100 * k0),
        FreeParam("c_x", c0, 0.5 * c0, 0.0, 100 * c0),
    ]
    z = str(body["z"])
    rot = body.get("rotations", [])
    if rot:
        add_parameter(data, "l_x", 0.0, "m", "position of the mount along the body")
        free.append(FreeParam("l_x", 0.0, 0.5))
        z = f"{z} + l_x*({rot[0]['angle']})"
        rot[0]["inertia"] = f"({rot[0]['inertia']}) - m_x*l_x^2"
    body["mass"] = f"({body['mass']}) - m_x"
    data["coordinates"]["y_x"] = {"unit": "m", "description": "extra mass heave"}
    data.setdefault("points", {})["z_x"] = {"expr": z, "description": "mount point on the body"}
    data["bodies"]["extra_mass"] = {"mass": "m_x", "z": "y_x"}
    data["elements"]["mount_x"] = {
        "type": "spring",
        "top": "y_x",
        "bottom": "z_x",
        "force": "k_x*d",
    }
    data["elements"]["mount_x_damper"] = {
        "type": "damper",
        "top": "y_x",
        "bottom": "z_x",
        "force": "c_x*v",
    }
    name_model(data, "mode")

    def derived(values: dict[str, float]) -> dict[str, float]:
        if values.get("m_x", 0) > 0 and values.get("k_x", 0) > 0:
            return {"f_x_Hz": float(np.sqrt(values["k_x"] / values["m_x"]) / (2 * np.pi))}
        return {}

    return Augmentation(
        "unmodelled_mode", data, free, where=[ctx.heaviest_body], derived_values=derived
    )


def time_varying_damping(base: dict[str, Any], ctx: Context) -> Augmentation:
    """Damping that drifts linearly with time: ``c_d (t - t_mid) v`` at each damper."""
    data, free, where = clone(base), [], []
    data.setdefault("inputs", {})[DRIFT_INPUT] = {
        "unit": "s",
        "description": "time from the middle of the record",
    }
    for e in _targets(base, ctx, "damper"):
        s = ctx.elements[e]
        c_eq = s.force_scale / max(s.v_std, 1e-12)
        add_parameter(data, f"cd_{e}", 0.0, "N*s/m/s", f"damping drift rate at {e}")
        add_parallel(data, e, f"drift_{e}", f"cd_{e}*{DRIFT_INPUT}*v")
        free.append(FreeParam(f"cd_{e}", 0.0, 0.1 * c_eq / max(ctx.duration, 1e-9)))
        where.append(e)
    name_model(data, "drift")
    return Augmentation("time_varying_damping", data, free, where=where)


def sensor_delay(base: dict[str, Any], ctx: Context) -> Augmentation:
    """A delay per measured channel (relative to the inputs)."""
    terms = [MeasurementTerm("delay", c) for c in ctx.channels]
    free = [
        FreeParam(t.name, 0.0, ctx.sample_interval, -0.2 * ctx.duration, 0.2 * ctx.duration)
        for t in terms
    ]
    return Augmentation(
        "sensor_delay", clone(base), free, measurement=terms, where=list(ctx.channels)
    )


def sensor_offset(base: dict[str, Any], ctx: Context) -> Augmentation:
    """A bias and a gain error per measured channel."""
    terms, free = [], []
    for c in ctx.channels:
        b, g = MeasurementTerm("bias", c), MeasurementTerm("gain", c)
        terms += [b, g]
        free += [
            FreeParam(b.name, 0.0, 0.1 * ctx.channel_std[c]),
            FreeParam(g.name, 1.0, 0.05, 0.2, 5.0),
        ]
    return Augmentation(
        "sensor_offset", clone(base), free, measurement=terms, where=list(ctx.channels)
    )


# -- evidence rules: the residual signature that points to an effect --------------------------
#: What the pipeline's motion variables are, in words (prefix of the variable name -> phrase).
VARIABLE_WORDS = {
    "d_": "deflection",
    "v_": "deflection rate",
    "sign_v_": "sign of the deflection rate",
    "load_": "tyre load",
}


def _best(loc: ResidualAnalysis, prefix: str, where: list[str], key: str) -> tuple[float, str, str]:
    """Largest ``key`` of the conditioning variables ``prefix + element`` over the ``where``
    elements: (value, element, channel); (0, '', '') when none was analysed."""
    cond = loc.conditioning
    items = [
        (cond[prefix + e][key], e, loc.analysed[cond[prefix + e]["channel"]])
        for e in where
        if prefix + e in cond
    ]
    return max(items) if items else (0.0, "", "")


def _eta(prefix: str, text: str) -> Callable[[ResidualAnalysis, list[str]], dict]:
    """Evidence from the correlation ratio of the residual with a motion variable of ``where``."""

    def rule(loc: ResidualAnalysis, where: list[str]) -> dict:
        s, e, ch = _best(loc, prefix, where, "eta2")
        what = (
            f"the {VARIABLE_WORDS[prefix]} of {e}"
            if e
            else f"the {VARIABLE_WORDS[prefix]} (not analysed)"
        )
        return {"strength": s, "signature": f"{ch or 'the'} residual {text} {what} (eta^2 {s:.2f})"}

    return rule


def _tail(prefix: str, text: str) -> Callable[[ResidualAnalysis, list[str]], dict]:
    """Evidence from the residual power in the 5% largest values of a motion variable of ``where``
    (``text``: where, in words, e.g. 'in the 5% largest deflections')."""

    def rule(loc: ResidualAnalysis, where: list[str]) -> dict:
        s, e, ch = _best(loc, prefix, where, "tail_power_ratio")
        if not e:
            return {"strength": 0.0, "signature": f"no {VARIABLE_WORDS[prefix]} analysed"}
        return {
            "strength": (s - 1) / 10,
            "signature": f"{ch} residual power {s:.1f}x larger {text} of {e}",
        }

    return rule


def _band(loc: ResidualAnalysis, where: list[str]) -> dict:
    """Evidence from the residual spectrum: the band that stands highest above the noise floor."""
    band = loc.bands[0] if loc.bands else None
    text = (
        f"residual spectrum above the noise in {band['f0']:.3g}-{band['f1']:.3g} Hz, peak "
        f"{loc.peak_frequency:.3g} Hz"
        if band
        else "no band above the noise"
    )
    return {"strength": (band["excess"] / 100) if band else 0.0, "signature": text}


def _drift(loc: ResidualAnalysis, where: list[str]) -> dict:
    s = loc.conditioning.get("time", {}).get("eta2", 0.0)
    return {
        "strength": s,
        "signature": f"residual changes along the record (eta^2 on time {s:.2f})",
    }


def _lag(loc: ResidualAnalysis, where: list[str]) -> dict:
    name, worst = max(
        loc.input_correlation.items(), key=lambda kv: abs(kv[1]["max_abs_rho"]), default=("", {})
    )
    rho = worst.get("max_abs_rho", 0.0)
    return {
        "strength": abs(rho),
        "signature": f"{worst.get('channel') or 'the'} residual correlates with input {name or '-'} "
        f"at lag {worst.get('lag', 0)} samples (rho {rho:.2f})",
    }


def _sensor(loc: ResidualAnalysis, where: list[str]) -> dict:
    return {"strength": 0.0, "signature": f"per-channel bias and gain of {', '.join(where)}"}


# -- the registry ----------------------------------------------------------------------------
@dataclass(frozen=True)
class TruthSwitch:
    """How ``prove``'s independent simulator switches an effect on (:class:`prove_truth.TruthCase`
    fields), and the fitted parameter whose recovery is scored (name, true value)."""

    effect_params: dict[str, float] = field(default_factory=dict)
    delay: dict[str, float] = field(default_factory=dict)
    bias: dict[str, float] = field(default_factory=dict)
    gain: dict[str, float] = field(default_factory=dict)
    recover: tuple[str, float] | None = None


@dataclass(frozen=True)
class Effect:
    """One word of docs/conventions.md §3 as a diagnosis candidate.

    ``acts_on``: element type it augments (None: the whole model or the sensors); ``build``:
    baseline spec data + :class:`Context` -> :class:`Augmentation`; ``evidence``: residual
    analysis + the augmented elements -> ``{"strength", "signature"}``; ``truth``: nominal
    half-car parameters and the energy the nominal front damper dissipates over a record [J]
    -> its :class:`TruthSwitch`; ``needs``: an extra applicability test on the spec data;
    ``separates_from``: by the §3 word of an effect that can explain nearly the same record, the
    excitation that tells the two apart (read in either direction by ``decide``).
    """

    name: str
    acts_on: str | None
    build: Callable[[dict[str, Any], Context], Augmentation]
    evidence: Callable[[ResidualAnalysis, list[str]], dict]
    truth: Callable[[dict[str, float], float], TruthSwitch]
    needs: Callable[[dict[str, Any]], bool] | None = None
    separates_from: dict[str, str] = field(default_factory=dict)

    def applies(self, base: dict[str, Any]) -> bool:
        """Whether the spec has the elements this effect acts on."""
        if self.acts_on is not None and not two_point_elements(base, self.acts_on):
            return False
        return self.needs is None or self.needs(base)


def _mode_truth(nom: dict[str, float], energy: float) -> TruthSwitch:
    m, f = 60.0, 12.0
    k = m * (2 * np.pi * f) ** 2
    return TruthSwitch(
        {"m_e": m, "k_e": k, "c_e": 2 * 0.1 * np.sqrt(k * m), "l_e": 0.9}, recover=("m_x", m)
    )


_ENTRIES = (
    Effect(
        "coulomb_friction",
        "damper",
        coulomb_friction,
        _eta("sign_v_", "steps with"),
        lambda nom, E: TruthSwitch({"Fc": 30.0}, recover=("Fc_damper_front", 30.0)),
        separates_from={
            "hysteresis": "slow reversals: a low-velocity sine or triangle stroke, once with an "
            "amplitude well below and once well above the Dahl deflection scale d_h (dry friction "
            "jumps to its full force at every reversal whatever the amplitude; Dahl friction "
            "builds up over d_h, so small strokes see a spring, not a force step)",
        },
    ),
    Effect(
        "bump_stop",
        "spring",
        bump_stop,
        _tail("d_", "in the 5% largest deflections"),
        lambda nom, E: TruthSwitch(
            {"k_bs": 3 * nom["k_f"], "gap": 0.035}, recover=("gc_spring_front", 0.035)
        ),
        separates_from={
            "progressive_spring": "large single-stroke events through the whole travel, beyond "
            "the fitted gap (a slow ramp or one large bump), and strokes that stay inside the gap "
            "(a stop adds nothing inside its gap and stiffens abruptly at it; a progressive "
            "spring stiffens smoothly from the static position)",
        },
    ),
    Effect(
        "tyre_liftoff",
        "tyre",
        tyre_liftoff,
        _tail("load_", "at the 5% most extreme tyre loads"),
        lambda nom, E: TruthSwitch({"liftoff": 1.0}),
    ),
    Effect(
        "mount_compliance",
        "damper",
        mount_compliance,
        _band,
        lambda nom, E: TruthSwitch({"k_m": 1.5e5}, recover=("km_damper_front", 1.5e5)),
        needs=lambda base: any(
            _damper_coefficient(base, e) for e in two_point_elements(base, "damper")
        ),
    ),
    Effect(
        "asymmetric_damping",
        "damper",
        asymmetric_damping,
        _eta("v_", "depends on"),
        lambda nom, E: TruthSwitch({"asym": 0.4}, recover=("dc_damper_front", -0.4 * nom["c_f"])),
    ),
    Effect(
        "progressive_spring",
        "spring",
        progressive_spring,
        _tail("d_", "in the 5% largest deflections"),
        lambda nom, E: TruthSwitch({"k3": 2.0e6}, recover=("k3_spring_front", 2.0e6)),
    ),
    Effect(
        "tyre_damping",
        "tyre",
        tyre_damping,
        _band,
        lambda nom, E: TruthSwitch({"c_t": 300.0}, recover=("ct_tyre_front", 300.0)),
    ),
    Effect(
        "hysteresis",
        "damper",
        hysteresis,
        _band,
        lambda nom, E: TruthSwitch(
            {"F_h": 40.0, "sigma_h": 40.0 / 0.002}, recover=("Fh_damper_front", 40.0)
        ),
    ),
    Effect(
        "free_play",
        "damper",
        free_play,
        _eta("sign_v_", "steps with"),
        lambda nom, E: TruthSwitch({"play_rear": 0.002}, recover=("gp_damper_rear", 0.002)),
        needs=lambda base: any(
            _damper_coefficient(base, e) for e in two_point_elements(base, "damper")
        ),
    ),
    Effect("unmodelled_mode", None, unmodelled_mode, _band, _mode_truth),
    Effect(
        "time_varying_damping",
        "damper",
        time_varying_damping,
        _drift,
        lambda nom, E: TruthSwitch({"beta": np.log(1 / 0.75) / max(E, 1e-9)}),
    ),
    Effect(
        "sensor_delay",
        None,
        sensor_delay,
        _lag,
        lambda nom, E: TruthSwitch(
            delay={
                c: 0.006
                for c in ("body_acc_front", "body_acc_rear", "wheel_acc_front", "wheel_acc_rear")
            },
            recover=("delay_body_acc_front", 0.006),
        ),
    ),
    Effect(
        "sensor_offset",
        None,
        sensor_offset,
        _sensor,
        lambda nom, E: TruthSwitch(
            bias={"defl_rear": 0.0015},
            gain={"body_acc_rear": 1.06},
            recover=("bias_defl_rear", 0.0015),
        ),
    ),
)
#: The candidate effects by §3 word, in catalogue order.
REGISTRY: dict[str, Effect] = {e.name: e for e in _ENTRIES}
EFFECTS = tuple(REGISTRY)
#: §3 words with no candidate: ``other`` (the sparse-regression formula that no word covers).
UNBUILT_WORDS = ("other",)
VERDICT_WORDS = ("none", "parameter_error", *EFFECTS, *UNBUILT_WORDS)
