"""Generated model `qcar_maxwell_boucwen`: do not edit."""

# spec file: qcar_maxwell_boucwen.toml
