"""Generated model `oscillator`: do not edit."""

# spec file: oscillator.toml
