"""Generated model `fullcar`: do not edit."""

# spec file: fullcar.toml
