"""`fit damper` (laws from bench data) and `fit model` reporting (the estimator is in the engine)."""
