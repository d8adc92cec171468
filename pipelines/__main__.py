"""``python -m pipelines`` runs the ``chladni`` command line."""

import sys

from .cli import main

sys.exit(main())
