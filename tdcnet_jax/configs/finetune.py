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

The small-data choices (``config.finetune``, ``tdcnet_jax/training/finetune.py``) were chosen by
``benchmarks/finetune_sensor_shift.py --stage choices`` (docs/finetuning.md): the narrow synthetic
model pre-trained on stereo holes, fine-tuned on 32 frames of a see-through sensor (the large
shift) or of another stereo sensor (the small shift), 3/4 train and 1/4 validation, 10 epochs
at lr 1e-4; test RMSE in metres over the transparent pixels (2026-12-25, one seed each; (a) is
the pre-trained model as is: 0.1075 large, 0.0544 small):

    choice (one field changed)                      large shift   small shift
    BatchNorm updated, all parts, no warm-up (was)     0.0649        0.0540
    finetune.batch_norm = "frozen"  (chosen)           0.0503        0.0553
    finetune.trainable = "fusion_decoder"              0.0615        0.0540
    finetune.trainable = "decoder"                     0.0619        0.0540
    optim.warmup_steps = 10                            0.0626        0.0534
    finetune.beta = "continue"                         0.0679        0.0532
    optim.lr = 3e-4                                    0.0732        0.0559
    optim.lr = 3.3e-5                                  0.0593        0.0534
    frozen BatchNorm and lr 3.3e-5                     0.0561        0.0552
    frozen BatchNorm and 10 warm-up steps              0.0518        0.0556

Frozen BatchNorm statistics cut the large shift's error by 22 % (16 frames: 0.0694 to 0.0546)
and cost about 0.001 m on the small shift (64 frames, three data orders: 0.0546-0.0559 against
0.0544-0.0545 updated), where every choice lies within 0.0532-0.0559; the rest stay at their
defaults (all parts train, no warm-up, beta restarts at alpha).
Mixing the source data back in is ``--config.data.train=SOURCE:train,rgbd_folder:train
--config.data.train_weights=0.2,0.8`` (not measured: the experiment's two sets are both
rgbd_folder datasets).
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
    config.finetune.batch_norm = "frozen"  # the source's running statistics (docstring)
    config.optim.lr = 1e-4
    config.num_epochs = 10
    config.optim.lr_milestones = (7,)
    config.batch_size = 8
    config.eval_batch_size = 8
    config.log_every_steps = 10
    config.checkpoint_every_steps = 200
    return config
