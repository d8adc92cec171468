"""``python -m chladni_models`` runs the ``chladni`` command line."""

import sys

from .cli import main

sys.exit(main())
