"""Code generated from ``derive/specs/*.toml`` by ``python -m halfcar_opt derive``: do not edit."""
