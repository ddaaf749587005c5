"""Generated model `halfcar` from halfcar.toml: do not edit."""
