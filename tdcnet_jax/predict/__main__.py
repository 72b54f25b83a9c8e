"""``python -m tdcnet_jax.predict``: the command line of ``tdcnet_jax.commands.predict``."""

import sys

from tdcnet_jax.commands.predict import main

sys.exit(main())
