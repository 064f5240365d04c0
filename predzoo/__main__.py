"""``python -m predzoo``: the same as the ``predzoo`` console script (and what torchrun launches)."""

import sys

from predzoo.cli import main

sys.exit(main())
