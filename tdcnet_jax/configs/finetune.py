"""Fine-tune the converted official weights on your own captures (the ``rgbd_folder`` dataset).

    python -m tdcnet_jax.convert --torch TransCG_checkpoint.7z --out checkpoints/transcg_official
    python train.py --config configs/finetune.py --workdir runs/finetune \\
        --config.data.manual_dir.rgbd_folder=/path/to/captures

The captures follow the layout of ``tdcnet_jax/data/rgbd_folder.py`` (RGB, raw depth,
ground-truth depth, optional transparent-object masks, one camera file); the last 20 % of the
scenes (or ``split.json``'s test scenes) are held out and evaluated at the end, beside the raw
depth and inpainting baselines. Training starts at step 0 from ``init_from`` (with its
architecture: the train command takes the model fields from its stored config, those given as
``--config.model.*`` flags aside) with a fresh optimizer, a
learning rate ten times below the paper's and a few epochs, as a small set of one's own domain
wants. The init_from weights are validated and saved as step 0: the kept checkpoint is the best
on the validation slice, step 0 included (results.json's ``meta.selection`` says which step won
and the gain over step 0). Another starting point: ``--config.init_from=runs/transcg`` (a
workdir: its best step) or ``runs/transcg/checkpoints/4000``; a variant model:
``--config.init_from_strict=False``. The depth loss covers the whole frame
(``loss.outside_weight = 1``, docs/whole_frame.md), so that what predict writes is right outside
the objects too; ``--config.loss.outside_weight=0`` is the paper's masked loss.
"""

from tdcnet_jax.configs import default


def get_config():
    config = default.get_config()
    config.init_from = "checkpoints/transcg_official"
    config.data.train = "rgbd_folder:train"
    config.data.eval = "rgbd_folder:test"
    config.data.val_fraction = 0.1  # a held-out slice of the training scenes' frames selects
    config.data.use_depth_aug = False
    # Supervise the whole frame, not only the transparent mask (docs/whole_frame.md): the
    # output predict writes is then right outside the objects too.
    config.loss.outside_weight = 1.0
    config.optim.lr = 1e-4
    config.num_epochs = 10
    config.optim.lr_milestones = (7,)
    config.batch_size = 8
    config.eval_batch_size = 8
    config.log_every_steps = 10
    config.checkpoint_every_steps = 200
    return config
