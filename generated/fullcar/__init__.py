"""Generated model `fullcar` from fullcar.toml: do not edit."""
