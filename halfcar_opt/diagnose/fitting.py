"""Diagnose's names for the one output-error estimator, :mod:`halfcar_opt.engine.estimation`.

``fit model`` and ``diagnose`` share it (multiple shooting with exact sensitivities, sensor
terms, initial-state offsets, several records); this module only keeps the names the
diagnosis modules import, so that they read as before.
"""

from halfcar_opt.engine.estimation import (
    FitData,
    FreeParam,
    MeasurementTerm,
    Plant,
    PlantFit,
    channel_nrmse,
    estimate_entry,
    fit,
    format_estimate,
    sensitivities,
)

__all__ = [
    "FitData",
    "FreeParam",
    "MeasurementTerm",
    "Plant",
    "PlantFit",
    "channel_nrmse",
    "estimate_entry",
    "fit",
    "format_estimate",
    "sensitivities",
]
