"""Model-data mismatch diagnosis: locate the residual, name the physics left out, model it, decide.

Modules: :mod:`.fitting` (output-error fits of augmented models), :mod:`.specedit` (spec
augmentation as TOML data), :mod:`.candidates` (the catalogue of docs/conventions.md §3 as spec
augmentations), :mod:`.locate` (residual analysis), :mod:`.sindy` (sparse regression fallback),
:mod:`.decide` (the verdict), :mod:`.pipeline` (the whole diagnosis), :mod:`.report` (plots, Markdown,
JSON).  See docs/diagnose.md.
"""
