"""``python -m brs_jax.data``: see ``brs_jax.data.cli``."""

import sys

from brs_jax.data.cli import main

sys.exit(main())
