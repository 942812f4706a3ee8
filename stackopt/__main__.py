"""``python -m stackopt``: the ``stackopt`` command."""

import sys

from .cli import main

if __name__ == "__main__":  # importing the module (autodoc, doctests) must not run the command
    sys.exit(main())
