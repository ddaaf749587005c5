"""Command-line options of the ride problem (objective, limits, grid) shared by ``optimize`` and
``study``, kept free of heavy imports so the parser builds without loading CasADi."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from halfcar_opt.optimize.ride_problem import RideSpec


def add_spec_options(p: argparse.ArgumentParser) -> None:
    """``--spec`` and ``--param``: which vehicle, with which parameter values."""
    g = p.add_argument_group("vehicle")
    g.add_argument(
        "--spec",
        default="halfcar",
        help="shipped spec (halfcar, quartercar, fullcar) or a .toml path [default halfcar]",
    )
    g.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a spec parameter (repeatable), e.g. --param M=400",
    )


def spec_model(args: argparse.Namespace) -> tuple[Any, Any]:
    """The model and parameter vector of ``--spec`` / ``--param``."""
    from halfcar_opt.engine.overrides import model_and_params

    return model_and_params(args.spec, args.param)


def comfort_channels(text: str | None) -> tuple[tuple[str, float], ...]:
    """``NAME[:WEIGHT],...`` of ``--comfort`` as (name, weight) pairs (weight 1 by default)."""
    from halfcar_opt.errors import UserError

    if not text:
        return ()
    out = []
    for item in text.split(","):
        name, _, weight = item.strip().partition(":")
        try:
            out.append((name.strip(), float(weight) if weight else 1.0))
        except ValueError:
            raise UserError(
                f"--comfort item '{item}': expected NAME or NAME:WEIGHT with a number"
            ) from None
    return tuple(out)


def add_ride_options(p: argparse.ArgumentParser, force_max_default: float | None = None) -> None:
    """Objective, limits and grid options shared by the optimisers and the study."""
    add_spec_options(p)
    g = p.add_argument_group("objective and limits")
    g.add_argument(
        "--weighting",
        choices=("plain", "wk"),
        default="plain",
        help="plain RMS, or ISO 2631-1 Wk-weighted (causal filter) [default plain]",
    )
    g.add_argument(
        "--pitch-weight",
        type=float,
        default=0.0,
        metavar="M",
        help="add L^2 * mean(pitch_acc^2) to the objective, L in m [default 0]",
    )
    g.add_argument(
        "--comfort",
        default=None,
        metavar="NAME[:W],...",
        help="comfort channels and weights, J^2 = sum W^2 mean(NAME^2), e.g. "
        "body_acc,pitch_acc:1.1,roll_acc:0.75 [default body_acc]",
    )
    g.add_argument(
        "--rattle",
        type=float,
        default=0.075,
        metavar="M",
        help="suspension travel limit |defl| from equilibrium [default 0.075 m]",
    )
    g.add_argument(
        "--no-tyre-contact",
        action="store_true",
        help="drop the limit dynamic tyre force >= -static load",
    )
    g.add_argument(
        "--force-max",
        type=float,
        default=force_max_default,
        metavar="N",
        help=f"bound on |F| [N] [default {force_max_default or 'none'}]",
    )
    g.add_argument(
        "--dt", type=float, default=None, metavar="S", help="RK4 grid step [default 0.005 s]"
    )
    g.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="grid length [default: bump until 3 s after the rear wheel left it, else 8 s]",
    )


def ride_spec(args: argparse.Namespace) -> RideSpec:
    """The RideSpec of the parsed options."""
    from halfcar_opt.optimize.ride_problem import RideSpec

    return RideSpec(
        weighting=args.weighting,
        pitch_weight=args.pitch_weight,
        rattle=args.rattle,
        tyre_contact=not args.no_tyre_contact,
        force_max=args.force_max,
        comfort=comfort_channels(args.comfort),
        **({"c_max": args.c_max} if getattr(args, "c_max", None) else {}),
    )


def grid_step(args: argparse.Namespace) -> float:
    """--dt or the default step [s]."""
    from halfcar_opt.optimize.ride_problem import DEFAULT_DT

    return args.dt if args.dt is not None else DEFAULT_DT
