"""The ``main()`` of each command line, one module per command (the top layer of the package).

    train.py                      -> tdcnet_jax.commands.train.main
    evaluate.py                   -> tdcnet_jax.commands.evaluate.main
    python -m tdcnet_jax.predict  -> tdcnet_jax.commands.predict.main
    python -m tdcnet_jax.convert  -> tdcnet_jax.commands.convert.main
    python -m tdcnet_jax.data.prepare -> tdcnet_jax.data.prepare.main

Each one fails the same way, through ``tdcnet_jax.commands.cli``. Importing a module here defines no flag:
the absl commands define theirs when ``main()`` runs, so several can be imported together.
"""
