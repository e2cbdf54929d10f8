"""``python -m worker``: the ``approxik-worker`` command."""
import sys

from .main import main

sys.exit(main())
