"""halfcar_opt: symbolic suspension models, CasADi simulation, fitting and optimal damping.

The public API, flat, for notebooks and scripts (``docs/api.md``)::

    import halfcar_opt as hc

    sc = hc.Scenario(road="bump", speed=10.0, damper="paper")
    df = hc.simulate(sc)  # column t [s] + every channel, df.attrs["units"]
    hc.rms(df["body_acc"])  # RMS body acceleration [m/s^2]
    hc.sensitivity(sc, ["a_7", "M"])  # exact d RMS / d (law coefficient, spec parameter)

Names load on first use (PEP 562): ``import halfcar_opt`` imports none of CasADi, SymPy, SciPy,
pandas or matplotlib (``tests/test_imports.py``).
"""

from __future__ import annotations

import importlib

TYPE_CHECKING = False  # typing itself costs ~25 ms to import; type checkers read this as True
if TYPE_CHECKING:
    from typing import Any

__version__ = "0.1.0"

#: public name -> (module, attribute). Attribute names differ from the public name only where
#: the module's own name would clash with a subpackage (``diagnose``, ``export_c``).
_API: dict[str, tuple[str, str]] = {
    # models and runs
    "load_model": ("halfcar_opt.engine.model", "load_model"),
    "Model": ("halfcar_opt.engine.model", "Model"),
    "Scenario": ("halfcar_opt.engine.scenario", "Scenario"),
    "build_simulator": ("halfcar_opt.engine.scenario", "build_simulator"),
    "simulate": ("halfcar_opt.engine.scenario", "simulate"),
    "sensitivity": ("halfcar_opt.engine.scenario", "sensitivity"),
    "Simulator": ("halfcar_opt.engine.integrators", "Simulator"),
    "SimResult": ("halfcar_opt.engine.integrators", "SimResult"),
    "rms_metric": ("halfcar_opt.engine.integrators", "rms_metric"),
    "ClosedLoop": ("halfcar_opt.engine.system", "ClosedLoop"),
    "RoadExcitation": ("halfcar_opt.engine.excitation", "RoadExcitation"),
    "SampledExcitation": ("halfcar_opt.engine.excitation", "SampledExcitation"),
    "parse_road": ("halfcar_opt.engine.roads", "parse_road"),
    "BumpRoad": ("halfcar_opt.engine.roads", "BumpRoad"),
    "SineRoad": ("halfcar_opt.engine.roads", "SineRoad"),
    "ISO8608Road": ("halfcar_opt.engine.roads", "ISO8608Road"),
    "CsvRoad": ("halfcar_opt.engine.roads", "CsvRoad"),
    "read_recording": ("halfcar_opt.engine.recording", "read_recording"),
    "Recording": ("halfcar_opt.engine.recording", "Recording"),
    # damper laws
    "load_law": ("halfcar_opt.engine.dampers", "load_law"),
    "LinearDamper": ("halfcar_opt.engine.dampers", "LinearDamper"),
    "PolynomialDamper": ("halfcar_opt.engine.dampers", "PolynomialDamper"),
    "TableDamper": ("halfcar_opt.engine.dampers", "TableDamper"),
    "family_of": ("halfcar_opt.engine.law_families", "family_of"),
    # metrics
    "rms": ("halfcar_opt.engine.metrics", "rms"),
    "peak": ("halfcar_opt.engine.metrics", "peak"),
    "wk_weighted_rms": ("halfcar_opt.engine.metrics", "wk_weighted_rms"),
    "settling_time": ("halfcar_opt.engine.metrics", "settling_time"),
    "channel_summary": ("halfcar_opt.engine.metrics", "channel_summary"),
    "headline_metrics": ("halfcar_opt.engine.run_metrics", "headline_metrics"),
    # fit
    "Estimator": ("halfcar_opt.engine.estimation", "Estimator"),
    "FitOptions": ("halfcar_opt.engine.estimation", "FitOptions"),
    "load_bench": ("halfcar_opt.fit.damper", "load_bench"),
    "fit_damper": ("halfcar_opt.fit.damper", "fit_damper"),
    # optimise
    "RideSpec": ("halfcar_opt.optimize.ride_problem", "RideSpec"),
    "RideScenario": ("halfcar_opt.optimize.ride_problem", "RideScenario"),
    "make_ride_scenario": ("halfcar_opt.optimize.ride_problem", "make_ride_scenario"),
    "parse_ride_scenarios": ("halfcar_opt.optimize.ride_problem", "parse_ride_scenarios"),
    "ForceOptimizer": ("halfcar_opt.optimize.force", "ForceOptimizer"),
    "force_problem": ("halfcar_opt.optimize.force", "force_problem"),
    "design_damper": ("halfcar_opt.optimize.damper", "design_damper"),
    "consistency_chain": ("halfcar_opt.optimize.chain", "consistency_chain"),
    # diagnose, export
    "diagnose_recording": ("halfcar_opt.diagnose.pipeline", "diagnose"),
    "export_c_library": ("halfcar_opt.export_c.writer", "export_c"),
    "UserError": ("halfcar_opt.errors", "UserError"),
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    """Load a public name from its module on first use and keep it."""
    if name not in _API:
        raise AttributeError(f"module 'halfcar_opt' has no attribute {name!r}")
    module, attribute = _API[name]
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
