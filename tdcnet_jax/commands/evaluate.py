"""Evaluate a checkpoint on test sets: the paper's table, results.json, report.html, per-image
metrics and error-map pictures.

    python evaluate.py --ckpt runs/transcg                       # a training workdir (best)
    python evaluate.py --ckpt checkpoints/transcg_official --split transcg:test
    python evaluate.py --ckpt runs/cgood --config configs/cleargrasp_ood.py \\
        --config.data.data_dir=/data/tfds --protocol full --out runs/cgood/eval_full

--ckpt: a model checkpoint (``python -m tdcnet_jax.convert`` output), a ``checkpoints/`` folder
or a training workdir (``--step`` picks a step, default the run's best by validation RMSE,
else the latest). Test sets: --split, else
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
(``tdcnet_jax.commands.cli``; ``TDCNET_DEBUG=1``: the traceback instead).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence

from absl import app, flags, logging

from tdcnet_jax import configs
from tdcnet_jax.commands import cli

FLAGS = flags.FLAGS


def define_flags() -> None:
    """The command's flags (once per process)."""
    from ml_collections import config_flags  # noqa: PLC0415

    if "ckpt" in FLAGS:
        return
    flags.DEFINE_string("ckpt", None, "model checkpoint, checkpoints/ folder or workdir")
    flags.DEFINE_integer("step", None, "training step to evaluate (default: the best by "
                         "validation RMSE, else the latest)")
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
    from tdcnet_jax import evaluation  # noqa: PLC0415
    from tdcnet_jax.configs import (
        default,  # noqa: PLC0415
        validation,  # noqa: PLC0415
    )
    from tdcnet_jax.runtime import host_memory, progress  # noqa: PLC0415

    host_memory.retain_freed_memory()
    progress.set_quiet(FLAGS.quiet)
    config = cli.config_flag_value("config")
    if config is not None:
        validation.validate(config)
    # The flags win; then the --config's evaluation fields; then (in evaluate_checkpoint) the
    # checkpoint config's test sets and batch size.
    present = {name: FLAGS[flag].value for name, flag in (
        ("protocol", "protocol"), ("num_pictures", "num_pictures"), ("num_worst", "num_worst"))
        if FLAGS[flag].present}
    given = {"splits": FLAGS.split, "batch_size": FLAGS.batch_size, "baselines": None,
             "protocol": FLAGS.protocol, "num_pictures": FLAGS.num_pictures,
             "num_worst": FLAGS.num_worst}
    if config is not None:
        settings = evaluation.EvalSettings.from_config(
            config, splits=FLAGS.split, batch_size=FLAGS.batch_size, **present)
        given = dataclasses.asdict(settings)
        given["splits"] = settings.splits or None
    data = (config or default.get_config()).data
    # Without --config the checkpoint's own generator settings name the synthetic scenes.
    synthetic = dict(data.get("synthetic") or {}) if config else {}
    done = evaluation.evaluate_checkpoint(
        FLAGS.ckpt, data, step=FLAGS.step, out_dir=FLAGS.out, force=FLAGS.force, **given,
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
    with cli.clean_errors(()):  # --config NAME -> the config's file
        argv = configs.with_config_files(sys.argv if argv is None else argv)
    app.run(lambda args: cli.run_main(_evaluate, args),
            argv=argv, flags_parser=cli.parse_flags)
