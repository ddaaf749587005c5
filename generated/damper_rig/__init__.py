"""Generated model `damper_rig`: do not edit."""

# spec file: damper_rig.toml
