"""Generated model `quartercar` from quartercar.toml: do not edit."""
