"""``python -m predzoo.synth.sumo_town synth --out DIR`` / ``report DIR``."""

from __future__ import annotations

import sys

from .cli import main

sys.exit(main())
