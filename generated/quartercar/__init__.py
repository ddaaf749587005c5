"""Generated model `quartercar`: do not edit."""

# spec file: quartercar.toml
