"""``python -m scanrig.bench``: the benchmark (see :mod:`scanrig.bench.run`)."""

import sys

from .run import main

sys.exit(main())
