"""``python -m tdcnet_jax.convert``: the command is ``tdcnet_jax.commands.convert``; the
conversion itself is ``tdcnet_jax.checkpoints.convert``."""
