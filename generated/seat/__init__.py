"""Generated model `seat` from seat.toml: do not edit."""
