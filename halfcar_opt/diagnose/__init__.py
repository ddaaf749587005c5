"""Model-data mismatch diagnosis: locate the residual, name the physics left out, model it, decide.

Modules: :mod:`.fitting` (diagnose's names for the engine's one output-error estimator),
:mod:`.candidates` (the catalogue of docs/conventions.md §3 as spec
augmentations), :mod:`.locate` (residual analysis), :mod:`.sindy` (sparse regression fallback),
:mod:`.decide` (the verdict, confidence, identifiability), :mod:`.pipeline` (the whole
diagnosis), :mod:`.records` (several records of one machine), :mod:`.prove` (the error-rate
benchmark), :mod:`.report` (plots, Markdown,
JSON).  See docs/diagnose.md.
"""
