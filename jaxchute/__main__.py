"""``python -m jaxchute``: the same CLI as the ``jaxchute`` command."""

import sys

from jaxchute.cli import main

if __name__ == "__main__":
    sys.exit(main())
