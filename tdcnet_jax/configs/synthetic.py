"""The built-in synthetic transparent-object scenes, sized for a 2-core CPU (the main job).

    python train.py --config configs/synthetic.py --workdir runs/synthetic

Nothing needs downloading: the first run generates 300 procedural scenes (tdcnet_jax.data.synthetic)
into ``data.data_dir`` and prepares them as the TFDS dataset ``synthetic_transparent``. A narrow
TDCNet at 96x128 then trains for a few minutes with the paper's recipe and is evaluated on the
synthetic test split with the official protocol, beside the raw-depth and inpainting baselines.

``configs/synthetic.py:tiny`` (``--config synthetic:tiny``) is the smoke run: a tiny model at
32x48 for 5 epochs, checkpointing every 2 steps (the end-to-end tests run it).

The full-size model on the same data: ``--config.model=...`` fields back to configs/default.py's
(``--config.model.embed_dim=24 --config.model.branches.swin.depths=2,2,6,2 ...``) and
``--config.data.image_size=240,320``.
"""

from tdcnet_jax.configs import default
from tdcnet_jax.errors import UserError

# Variants: field overrides applied after the main job's settings (``get_config(variant)``).
VARIANTS = {
    "": {},
    "tiny": {
        "model.embed_dim": 8, "model.branches.swin.depths": (1, 1, 1, 1),
        "model.branches.swin.num_heads": (1, 1, 1, 1), "model.branches.swin.window_size": 4,
        "model.decoder_features": 16, "model.branches.cnn.stem_features": 8,
        "model.branches.cnn.blocks_per_stage": (1, 1, 1, 1),
        "data.image_size": (32, 48), "data.num_workers": 0, "data.val_fraction": 0.2,
        "batch_size": 4, "eval_batch_size": 4, "num_epochs": 5, "optim.lr_milestones": (3, 4),
        "log_every_steps": 1, "checkpoint_every_steps": 2, "num_eval_pictures": 1,
    },
}


def get_config(variant: str = ""):
    """The main job; ``variant``: a key of ``VARIANTS`` ("tiny": the smoke run)."""
    if variant not in VARIANTS:
        raise UserError(f"configs/synthetic.py:{variant}: expected one of "
                         f"{', '.join(repr(v) for v in VARIANTS)}")
    config = default.get_config()
    config.data.train = "synthetic_transparent:train"
    config.data.eval = "synthetic_transparent:test"
    config.data.data_dir = "runs/tensorflow_datasets"
    config.data.synthetic.num_scenes = 300
    config.data.image_size = (96, 128)
    config.data.val_fraction = 0.05
    config.data.use_depth_aug = False
    config.data.num_workers = 1

    # The depth loss over the rest of the frame too, so that what predict writes is right over
    # the whole frame (docs/whole_frame.md: whole-frame RMSE 0.305 -> 0.029 m, and the paper's
    # masked RMSE 0.049 -> 0.047 m); the paper-reproduction configs keep the paper's loss (0).
    config.loss.outside_weight = 1.0

    config.model.embed_dim = 8
    config.model.branches.swin.depths = (1, 1, 1, 1)
    config.model.branches.swin.num_heads = (1, 1, 1, 1)
    config.model.decoder_features = 32
    config.model.branches.swin.drop_path_rate = 0.0

    config.batch_size = 16
    config.eval_batch_size = 16
    config.num_epochs = 12
    config.optim.lr_milestones = (8, 11)
    config.log_every_steps = 10
    config.checkpoint_every_steps = 100
    config.num_eval_pictures = 4
    for field, value in VARIANTS[variant].items():
        *parents, leaf = field.split(".")
        node = config
        for name in parents:
            node = node[name]
        node[leaf] = value
    return config
