"""``python -m misen_app`` is the ``misen`` console script."""

import sys

from misen_app.cli import main

if __name__ == "__main__":
    sys.exit(main())
