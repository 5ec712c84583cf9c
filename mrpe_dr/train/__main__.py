"""``python -m mrpe_dr.train`` and ``torchrun -m mrpe_dr.train``: :func:`mrpe_dr.train.main`."""

import sys

from . import main

sys.exit(main())
