"""``python -m stackopt``: the ``stackopt`` command."""

import sys

from .cli import main

sys.exit(main())
