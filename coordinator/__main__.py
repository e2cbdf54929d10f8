"""``python -m coordinator``: the ``approxik`` command."""
import sys

from .cli import main

sys.exit(main())
