"""halfcar_opt: symbolic suspension models, CasADi simulation, fitting and optimal damping."""

__version__ = "0.1.0"
