"""Generated model `friction_stage`: do not edit."""

# spec file: friction_stage.toml
