"""Generated model `quartercar_maxwell_boucwen` from quartercar_maxwell_boucwen.toml: do not edit."""
