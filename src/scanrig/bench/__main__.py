"""``python -m scanrig.bench``: the benchmark, and its child processes (see :func:`scanrig.bench.run.main`)."""

import sys

from .run import main

sys.exit(main())
