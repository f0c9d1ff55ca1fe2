"""``python -m coherent_lightcuts``: the command line, as the ``coherent-lightcuts`` script."""

import sys

from .cli import main

if __name__ == "__main__":  # not when merely imported (pydoc, a module walk)
    sys.exit(main())
