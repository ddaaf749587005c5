"""Argument blocks shared by several commands (``--spec``, ``--damper``) and the damper-law rule.

Command modules may not import each other (tests/test_layering.py), so options that several
commands take in the same words live here, beside :mod:`halfcar_opt.cli`.

The damper-law rule (docs/dampers.md; :func:`halfcar_opt.engine.scenario.damper_for`, which the
Python API's ``Scenario(damper=None)`` follows too): ``--damper`` not given means

* the command's car damper (``paper``, the seed's polynomial; ``linear`` for ``fit model``,
  ``diagnose`` and ``study frequency``) on a road vehicle (a spec with road inputs: the half car,
  quarter car, full car, a user's car), laws the seed identified for a car's dampers;
* nothing to choose on a spec without damper ports;
* an error on any other spec with damper ports (a seat, a damper rig): a car damper on a seat
  damper would be a silent physical choice, so the user names the law (``--damper none`` for
  zero force, ``linear``, ``paper`` or a law file) and the message names the ports.
"""

from __future__ import annotations

import argparse


def add_spec_option(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--spec NAME|FILE.toml`` (default halfcar)."""
    p.add_argument(
        "--spec",
        default="halfcar",
        help="shipped spec name or path to a .toml spec (default halfcar)",
    )


def add_damper_option(
    p: argparse.ArgumentParser | argparse._ArgumentGroup, car_default: str = "paper"
) -> None:
    """``--damper LAW`` with no silent default off a car: see :func:`damper_choice`."""
    p.add_argument(
        "--damper",
        default=None,
        metavar="LAW",
        help="law of the spec's damper ports: linear | paper | none (zero force) | path to a "
        f"damper-law TOML (default: {car_default} on a road vehicle; any other spec with a "
        "damper port needs it)",
    )


def damper_choice(spec: str, damper: str | None, car_default: str = "paper") -> str:
    """The damper law to use for ``spec``: the rule of
    :func:`halfcar_opt.engine.scenario.damper_for` (``damper`` when given)."""
    if damper is not None:
        return damper
    from halfcar_opt.engine.model import load_model
    from halfcar_opt.engine.scenario import damper_for

    return damper_for(load_model(spec), None, car_default)
