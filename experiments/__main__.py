"""``python -m ftsmc_experiments``: the command line ``ftsmc``."""
import sys

from .cli import main

sys.exit(main())
