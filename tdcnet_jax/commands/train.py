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
