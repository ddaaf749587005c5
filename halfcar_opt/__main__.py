"""Entry point for ``python -m halfcar_opt``."""

from halfcar_opt.cli import main

raise SystemExit(main())
