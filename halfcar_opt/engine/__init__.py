"""The engine: model, closed loop, excitation, roads, dampers, integrators, recordings, metrics,
scenarios and the output-error estimator.  Imports only itself, errors, derive and generated."""
