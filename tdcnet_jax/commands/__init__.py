"""The ``main()`` of each command line, one module per command (the top layer of the package).

    train.py                          -> tdcnet_jax.commands.train.main     (tdcnet-train)
    evaluate.py                       -> tdcnet_jax.commands.evaluate.main  (tdcnet-evaluate)
    python -m tdcnet_jax.predict      -> tdcnet_jax.commands.predict.main   (tdcnet-predict)
    python -m tdcnet_jax.convert      -> tdcnet_jax.commands.convert.main   (tdcnet-convert)
    python -m tdcnet_jax.data.prepare -> tdcnet_jax.commands.prepare.main   (tdcnet-prepare)
    python -m tdcnet_jax.export       -> tdcnet_jax.commands.export.main    (tdcnet-export)

Each one fails the same way, through ``tdcnet_jax.commands.cli``: a ``tdcnet_jax.errors.UserError``
ends it with one ``error:`` line and exit status 2; anything else is a bug and keeps its
traceback. Importing a module here defines no flag: the absl commands define theirs when
``main()`` runs, so several can be imported together. The library never imports this package.
"""
