"""Generated model `friction_stage` from friction_stage.toml: do not edit."""
