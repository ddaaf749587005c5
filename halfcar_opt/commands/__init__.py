"""Sub-commands of the halfcar_opt command line, one module each."""
