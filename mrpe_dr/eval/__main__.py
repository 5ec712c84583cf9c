"""``python -m mrpe_dr.eval`` (see :mod:`mrpe_dr.eval`)."""

import sys

from mrpe_dr.eval.cli import main

if __name__ == "__main__":
    sys.exit(main())
