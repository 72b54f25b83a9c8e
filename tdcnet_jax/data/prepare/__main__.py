"""``python -m tdcnet_jax.data.prepare``: the command is ``tdcnet_jax.commands.prepare``."""

import sys

from tdcnet_jax.commands.prepare import main

sys.exit(main())
