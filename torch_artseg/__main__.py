"""``python -m torch_artseg``: the ``artseg`` command line (see :mod:`torch_artseg.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
