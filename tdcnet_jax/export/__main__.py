"""``python -m tdcnet_jax.export``: the command is ``tdcnet_jax.commands.export``."""

import sys

from tdcnet_jax.commands.export import main

sys.exit(main())
