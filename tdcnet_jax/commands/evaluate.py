"""Evaluate a checkpoint on test sets: the paper's table, results.json, report.html, per-image
metrics and error-map pictures.

    python evaluate.py --ckpt runs/transcg                       # a training workdir (latest)
    python evaluate.py --ckpt checkpoints/transcg_official --split transcg:test
    python evaluate.py --ckpt runs/cgood --config configs/cleargrasp_ood.py \\
        --config.data.data_dir=/data/tfds --protocol full --out runs/cgood/eval_full

--ckpt: a model checkpoint (``python -m tdcnet_jax.convert`` output), a ``checkpoints/`` folder
or a training workdir (``--step`` picks a step, default the latest). Test sets: --split, else
the --config's ``data.eval``, else the checkpoint config's ``data.eval`` (a converted official
checkpoint has none: give --split or --config). --protocol, --num_pictures, --num_worst and
--batch_size default to the --config's eval_protocol, num_eval_pictures, num_worst_pictures and
eval_batch_size. Image size
and depth range always come from the checkpoint (what the model was trained with); dataset
locations and reading settings from --config (default configs/default.py), every field
overridable (``--config.data.num_workers=0``). The built-in ``synthetic_transparent`` is
generated on first use with the --config's ``data.synthetic`` settings (without --config the
checkpoint config's, else ``tdcnet_jax.data.SYNTHETIC_DEFAULTS``; scenes already generated with
other settings are refused, naming the folder); a real dataset is prepared from
``--config.data.manual_dir.<name>``. Outputs (default ``<workdir>/eval/step_<N>/`` or
``<checkpoint>_eval/``, or --out): ``results.json``, ``report.html`` (open it in a browser: the
table, a histogram of per-image RMSE, the pictures), ``per_image_<set>.csv`` (every frame's id,
metrics and masked-pixel count), ``rmse_histogram_<set>.png`` and ``pictures/<set>/*.png``
(``first_<k>_<id>_rmse<r>.png``, ``worst_<rank>_<id>_rmse<r>.png``); a results.json already
there is replaced only with --force (checked before the evaluation). --quiet: no progress
output (else a bar on a terminal, a line per 10 % in a log).
Wrong use (flag errors included) ends with one ``error: ...`` line on stderr and exit status 2
(``tdcnet_jax.cli``; ``TDCNET_DEBUG=1``: the traceback instead).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from absl import app, flags, logging

from tdcnet_jax import cli, configs

FLAGS = flags.FLAGS


def define_flags() -> None:
    """The command's flags (once per process)."""
    from ml_collections import config_flags  # noqa: PLC0415

    if "ckpt" in FLAGS:
        return
    flags.DEFINE_string("ckpt", None, "model checkpoint, checkpoints/ folder or workdir")
    flags.DEFINE_integer("step", None, "training step to evaluate (default: the latest)")
    config_flags.DEFINE_config_file(
        "config", None, "experiment config (a name such as transcg, or a file) for data "
        "locations and test sets",
        lock_config=True)
    flags.DEFINE_string("split", None, "comma-separated test sets, e.g. transcg:test")
    flags.DEFINE_enum("protocol", "official", ["official", "full"],
                      "official: the 144x256 nearest grid (docs/protocol.md); full: model size")
    flags.DEFINE_string("out", None, "output folder (default beside the checkpoint)")
    flags.DEFINE_integer("num_pictures", 4, "error-map pictures of the first frames per test set",
                         lower_bound=0)
    flags.DEFINE_integer("num_worst", 4, "error-map pictures of the highest-RMSE frames per test "
                         "set", lower_bound=0)
    flags.DEFINE_bool("quiet", False, "no progress bars or progress lines")
    flags.DEFINE_integer("batch_size", None, "eval batch (default: the config's eval_batch_size)",
                         lower_bound=1)
    flags.DEFINE_bool("force", False, "replace the results.json --out already holds")


def _expected_errors() -> tuple[type[BaseException], ...]:
    from tdcnet_jax import checkpointing, config_validation, evaluation  # noqa: PLC0415
    from tdcnet_jax.data import files  # noqa: PLC0415

    return (checkpointing.CheckpointError, evaluation.EvaluationError,
            files.DatasetNotFoundError, files.CorruptFileError, files.DepthUnitError,
            config_validation.ConfigError)


def _evaluate(argv: Sequence[str]) -> None:
    if len(argv) > 1:
        raise cli.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    if not FLAGS.ckpt:
        raise cli.UsageError("--ckpt is required: a model checkpoint, a checkpoints/ folder or a "
                             "training workdir")

    if not FLAGS["verbosity"].present:
        # orbax and TFDS log every file at INFO and TFDS warns about folders it looks into;
        # errors that matter reach the user as the one line below.
        logging.set_verbosity(logging.ERROR)
    from tdcnet_jax import config_validation, evaluation, host_memory, progress  # noqa: PLC0415
    from tdcnet_jax.configs import default  # noqa: PLC0415

    host_memory.retain_freed_memory()
    progress.set_quiet(FLAGS.quiet)
    config = cli.config_flag_value("config")
    if config is not None:
        config_validation.validate(config)
    splits = FLAGS.split
    batch_size = FLAGS.batch_size
    protocol, num_pictures, num_worst = FLAGS.protocol, FLAGS.num_pictures, FLAGS.num_worst
    if config is not None:  # the flags win; then the --config's fields
        splits = splits or config.data.get("eval") or None
        batch_size = batch_size or config.get("eval_batch_size")
        if not FLAGS["protocol"].present:
            protocol = config.get("eval_protocol", protocol)
        if not FLAGS["num_pictures"].present:
            num_pictures = int(config.get("num_eval_pictures", num_pictures))
        if not FLAGS["num_worst"].present:
            num_worst = int(config.get("num_worst_pictures", num_worst))
    data = (config or default.get_config()).data
    # Without --config the checkpoint's own generator settings name the synthetic scenes.
    synthetic = dict(data.get("synthetic") or {}) if config else {}
    done = evaluation.evaluate_checkpoint(
        FLAGS.ckpt, data, splits=splits, step=FLAGS.step, protocol=protocol,
        out_dir=FLAGS.out, force=FLAGS.force, num_pictures=num_pictures, num_worst=num_worst,
        batch_size=batch_size,
        synthetic_scenes=synthetic.get("num_scenes"), synthetic_seed=synthetic.get("seed"),
        synthetic_sensors=synthetic.get("sensors"),
        progress=True)
    print(evaluation.format_table(done.results))
    print(f"wrote {done.results_path}" + (f" and {len(done.pictures)} pictures in "
                                          f"{done.results_path.parent / 'pictures'}"
                                          if done.pictures else ""))
    if done.report is not None:
        print(f"report: {done.report} (per-image metrics: "
              f"{', '.join(p.name for p in done.per_image)})")


def main(argv: Sequence[str] | None = None) -> None:
    """``python evaluate.py ...`` (argv: the whole command line, default sys.argv)."""
    define_flags()
    cli.list_flags_in_help(__name__)
    with cli.clean_errors((ValueError,)):  # --config NAME -> the config's file
        argv = configs.with_config_files(sys.argv if argv is None else argv)
    app.run(lambda args: cli.run_main(_evaluate, args, expected=_expected_errors()),
            argv=argv, flags_parser=cli.parse_flags)
