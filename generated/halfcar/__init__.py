"""Generated model `halfcar`: do not edit."""

# spec file: halfcar.toml
