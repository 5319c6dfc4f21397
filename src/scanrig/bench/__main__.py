"""``python -m scanrig.bench``: the benchmark (see :mod:`scanrig.bench.run`)."""

import sys

from scanrig.bench.run import main

sys.exit(main())
