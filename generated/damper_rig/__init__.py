"""Generated model `damper_rig` from damper_rig.toml: do not edit."""
