"""Trains TDCNet: ``python train.py --config configs/synthetic.py --workdir runs/synthetic``.

Any config field can be overridden: ``--config.batch_size=8 --config.optim.lr=5e-4``. Running the
same command again resumes from the latest checkpoint in ``--workdir``. Several hosts: start one
process per host with ``--coordinator_address HOST:PORT --num_processes N --process_id I``.
Progress: a bar on a terminal, a line per 10 % in a log, nothing with --quiet. Wrong use ends
with one ``error: ...`` line and exit status 2 (``tdcnet_jax.commands.cli``).
"""

from __future__ import annotations

import pathlib
import sys
from collections.abc import Sequence

from absl import app, flags, logging

from tdcnet_jax import configs
from tdcnet_jax.commands import cli

FLAGS = flags.FLAGS


def define_flags() -> None:
    """The command's flags (once per process)."""
    from ml_collections import config_flags  # noqa: PLC0415

    if "workdir" in FLAGS:
        return
    config_flags.DEFINE_config_file("config", None, "experiment config: a name (synthetic, "
                                    "transcg, ablation:fusion_none, ...) or a file",
                                    lock_config=True)
    flags.DEFINE_string("workdir", None, "folder for checkpoints, logs and results")
    flags.DEFINE_integer("max_steps", None, "stop (with a checkpoint) after this many steps")
    flags.DEFINE_string("coordinator_address", None, "multi-host: host:port of process 0")
    flags.DEFINE_integer("num_processes", None, "multi-host: number of processes")
    flags.DEFINE_integer("process_id", None, "multi-host: this process's index")
    flags.DEFINE_bool("quiet", False, "no progress bars or progress lines (data generation, "
                      "training, evaluation)")


def explicit_model_fields(argv: Sequence[str]) -> set[str]:
    """The ``config.model`` fields the command line sets (``--config.model.X=V`` or
    ``--config.model.X V``), as dotted names relative to ``model``."""
    prefix = "--config.model."
    return {a[len(prefix):].split("=", 1)[0] for a in argv if a.startswith(prefix)}


def with_source_architecture(config, argv: Sequence[str]):
    """``config`` with ``config.model`` taken from the ``init_from`` checkpoint's stored config
    (``warm_start.model_config_from_source``; the command line's model flags still win)."""
    import ml_collections  # noqa: PLC0415

    from tdcnet_jax import checkpoints  # noqa: PLC0415
    from tdcnet_jax.training import warm_start  # noqa: PLC0415

    source = str(config.init_from)
    try:
        stored = checkpoints.load_config(source)
    except FileNotFoundError as e:
        raise checkpoints.CheckpointError(f"--config.init_from {source}: {e}") from None
    if not stored.get("model"):
        return config  # a checkpoint without a model config: the config's own model
    explicit = explicit_model_fields(argv)
    model = warm_start.model_config_from_source(
        config.model.to_dict(), stored["model"], explicit, source=source,
        strict=bool(config.get("init_from_strict", True)))
    with config.unlocked():
        config.model = ml_collections.ConfigDict(model)
    kept = f" (the command line's {', '.join(sorted(explicit))} kept)" if explicit else ""
    print(f"init_from {source}: the model's architecture from its config{kept}", flush=True)
    return config


def _train(argv: Sequence[str]) -> None:
    del argv
    if not FLAGS["verbosity"].present:
        # orbax and TFDS log every file at INFO; what matters reaches the progress bar.
        logging.set_verbosity(logging.ERROR)
    import jax  # noqa: PLC0415 (after the flags: --help stays fast)

    from tdcnet_jax.configs import validation  # noqa: PLC0415
    from tdcnet_jax.runtime import host_memory, progress  # noqa: PLC0415
    from tdcnet_jax.training import trainer  # noqa: PLC0415

    host_memory.retain_freed_memory()  # before JAX makes its CPU client (see its docstring)
    progress.set_quiet(FLAGS.quiet)
    config = cli.config_flag_value("config")
    if config is None:
        cli.fail("--config is required, e.g. --config configs/synthetic.py")
    if not FLAGS.workdir:
        cli.fail("--workdir is required, e.g. --workdir runs/synthetic")
    # Before any work: the config's values, then the workdir (a workdir with checkpoints is
    # resumed).
    with cli.clean_errors(()):
        if config.get("init_from"):
            config = with_source_architecture(config, sys.argv[1:])
        validation.validate(config)
        cli.check_output_folder(FLAGS.workdir, "--workdir")
    if FLAGS.num_processes and FLAGS.num_processes > 1:
        # CPU processes exchange gradients through gloo (GPUs and TPUs use their own links).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=FLAGS.coordinator_address,
                                   num_processes=FLAGS.num_processes,
                                   process_id=FLAGS.process_id)
    workdir = pathlib.Path(FLAGS.workdir).expanduser()
    cli.enable_compilation_cache(workdir / "jax_cache")
    with cli.clean_errors(()):
        summary = trainer.train_and_evaluate(config, workdir, max_steps=FLAGS.max_steps)
    if summary["preempted"]:
        print(f"stopped at step {summary['step']} (checkpoint saved)", flush=True)
    elif summary["step"] < summary["total_steps"]:
        print(f"stopped at step {summary['step']} of {summary['total_steps']} (--max_steps)")
    else:
        print(f"done: {workdir / 'results.json'}", flush=True)


def main(argv: Sequence[str] | None = None) -> None:
    """``python train.py ...`` (argv: the whole command line, default sys.argv)."""
    define_flags()
    cli.list_flags_in_help(__name__)
    with cli.clean_errors(()):  # --config NAME -> the config's file
        argv = configs.with_config_files(sys.argv if argv is None else argv)
    app.run(_train, argv=argv,
            flags_parser=cli.parse_flags)
