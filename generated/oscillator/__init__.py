"""Generated model `oscillator` from oscillator.toml: do not edit."""
