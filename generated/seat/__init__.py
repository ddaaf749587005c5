"""Generated model `seat`: do not edit."""

# spec file: seat.toml
