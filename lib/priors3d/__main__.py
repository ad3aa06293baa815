"""``python -m priors3d <command>``: see :mod:`priors3d.cli`."""

from .cli import main

raise SystemExit(main())
