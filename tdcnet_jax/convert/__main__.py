"""``python -m tdcnet_jax.convert``: the command is ``tdcnet_jax.commands.convert``."""

import sys

from tdcnet_jax.commands.convert import main

sys.exit(main())
