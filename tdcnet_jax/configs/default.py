"""The paper's training recipe; every experiment config starts from this one.

Paper ("Implementation Details"): 320x240 input, batch 16, AdamW with lr
1e-3 (weight decay 0.01, PyTorch's default, which the official code ran), lr x0.1 at epochs 15 and
30, 40 epochs, squared masked depth loss plus the surface-normal smooth loss with alpha 0.1 and the
adaptive loss-ratio rule for beta.

The official configs differ (docs/protocol.md section 3): L1 depth loss
(``--config.loss.depth_loss=l1``), fixed beta 0.1 (``--config.loss.beta_mode=fixed``) and their
own milestones and epochs. Each experiment config says which values to change.
"""

import ml_collections

from tdcnet_jax.data import SYNTHETIC_DEFAULTS, real_datasets


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    # Fine-tuning: start at step 0 from these weights (a converted checkpoint, a training step
    # or a workdir: its best step by validation, else its latest) with a fresh optimizer; "" =
    # fresh weights. Those weights are validated and saved as step 0, which competes with the
    # fine-tuned epochs for the kept checkpoint. A workdir that has checkpoints resumes instead.
    # init_from_strict=False takes only the tensors whose path and shape match (a variant model)
    # and lists the newly initialised ones.
    config.init_from = ""
    config.init_from_strict = True
    # Small-data fine-tuning choices (tdcnet_jax.training.finetune; configs/finetune.py says
    # which the measurements chose): the parts the optimizer updates ("all", "fusion_decoder",
    # "decoder" or a comma list of parameter scopes), BatchNorm "update" (batch statistics) or
    # "frozen" (the source's running statistics), and beta "restart" (at loss.alpha) or
    # "continue" (the init_from run's final beta; needs init_from).
    config.finetune = ml_collections.ConfigDict(
        dict(trainable="all", batch_norm="update", beta="restart"))

    # Model attributes (tdcnet_jax.models.TDCNet); the defaults are the official architecture.
    config.model = ml_collections.ConfigDict(
        dict(
            embed_dim=24,  # C: both branches give features of widths C * 2^i
            # Each backbone's options (tdcnet_jax.models.BRANCHES), used when a branch uses it.
            branches=dict(
                cnn=dict(stem_features=64,  # the 7x7 stem
                         blocks_per_stage=(2, 2, 2, 2)),  # BasicBlocks per stage
                swin=dict(depths=(2, 2, 6, 2), num_heads=(3, 6, 12, 24), window_size=7,
                          drop_path_rate=0.1),
            ),
            decoder_features=128,
            mffm_variant="official",  # "official" or "paper" (the paper's MFFM formula)
            # The paper's ablations (TDCNet's docstring maps each table row to these): branch A
            # ("backboneA") and branch B, backbone "cnn" | "swin", input "depth" | "rgb" | "rgbd";
            # multi-scale fusion "mffm" | "ffm" (ToDE-Trans) | "none".
            backbone_a="cnn",
            input_a="depth",
            backbone_b="swin",
            input_b="rgbd",
            fusion="mffm",
            dtype="float32",
            # Per-block rematerialisation (jax.checkpoint) policy, tdcnet_jax/models/remat.py:
            # "none" or e.g. "nothing_saveable" (less activation memory, ~1 more forward).
            remat="none",
        )
    )

    config.data = ml_collections.ConfigDict()
    config.data.image_size = (240, 320)  # (H, W) at which the model runs
    config.data.depth_min = 0.0  # metres; raw and gt depth outside [min, max] become 0 (missing)
    config.data.depth_max = 10.0
    config.data.depth_norm = 1.0
    # "name:split" entries, joined by "+"; a mixture samples every example of the union equally.
    config.data.train = "transcg:train"
    config.data.eval = "transcg:test"  # test sets evaluated at the end (comma separated)
    config.data.val_fraction = 0.02  # held-out slice of the training split used for selection
    config.data.data_dir = "~/tensorflow_datasets"  # TFDS folder (prepared ArrayRecords)
    # Where the user's downloads live, per real dataset of the registry (TFDS manual_dir).
    config.data.manual_dir = ml_collections.ConfigDict({name: "" for name in real_datasets()})
    config.data.store_resized = True  # prepare at 320x240 instead of native resolution
    config.data.use_aug = True  # flips + RGB jitter/noise on the training split
    config.data.rgb_aug_prob = 0.8
    config.data.use_depth_aug = False  # official depth augmentation (handle_depth)
    config.data.rotation_deg = 0.0  # the paper's rotation augmentation; 0 = off (official)
    config.data.intrinsics_rule = "geometric"  # or "official": K x (W/1280, H/720)
    config.data.num_workers = 2  # grain worker processes (0 = read in the main process)
    config.data.prefetch = 2  # batches read ahead and placed on the devices ahead
    # Mixture weights of config.data.train's "+" entries, e.g. "0.5,0.5"; "" = proportional to
    # their sizes (every sample of the union equally likely, as the official concatenation).
    config.data.train_weights = ""
    config.data.read_threads = 1  # threads per worker reading batches (grain ReadOptions)
    # The built-in procedural dataset (tdcnet_jax.data.synthetic), generated on first use.
    config.data.synthetic = ml_collections.ConfigDict(dict(SYNTHETIC_DEFAULTS))

    config.loss = ml_collections.ConfigDict()
    config.loss.depth_loss = "l2"  # "l2" (paper), "l1" (official configs), "huber"
    config.loss.huber_k = 0.1
    # Weight of the same depth loss over the valid pixels outside the transparent mask, which
    # the paper leaves unconstrained (its output there is not depth a robot can use): 0 = the
    # paper's loss.
    config.loss.outside_weight = 0.0
    config.loss.alpha = 0.1  # smooth-loss weight before the loss-ratio rule lowers it
    config.loss.beta_mode = "adaptive"  # "adaptive" (paper) or "fixed" (beta = alpha)
    config.loss.ratio_threshold = 1.05
    config.loss.reduced_factor = 0.1
    config.loss.sticky = True  # once lowered, beta stays lowered

    config.optim = ml_collections.ConfigDict()
    config.optim.lr = 1e-3
    config.optim.weight_decay = 0.01
    config.optim.b1 = 0.9
    config.optim.b2 = 0.999
    config.optim.eps = 1e-8
    config.optim.lr_milestones = (15, 30)  # epochs at which lr is multiplied by lr_gamma
    config.optim.lr_gamma = 0.1
    config.optim.warmup_steps = 0  # linear lr warm-up over the first updates; 0 = none

    config.batch_size = 16  # global batch, over all devices and hosts
    # XLA:CPU's instruction scheduler for the train step (no effect on GPU/TPU): "auto" (and
    # "memory_optimized") = the memory-optimized one, a peak about 650 MiB smaller for a step
    # about 2 % slower than with "default", XLA's default (concurrency-optimized) one.
    config.cpu_train_schedule = "auto"
    config.eval_batch_size = 16
    config.num_epochs = 40
    config.log_every_steps = 50
    config.checkpoint_every_steps = 1000  # and at the end of every epoch
    config.keep_checkpoints = 3  # latest ones kept, besides the best by validation RMSE
    config.eval_protocol = "official"  # "official" (144x256 nearest, docs/protocol.md 4) or "full"
    # What the final evaluation scores beside the model (evaluation.EvalSettings reads these
    # evaluation fields, data.eval included, in one place): a comma-separated subset of
    # "raw_depth,inpainted_raw_depth", or "" for the model alone.
    config.eval_baselines = "raw_depth,inpainted_raw_depth"
    # Checkpoint selection: by the validation slice of the training split (data.val_fraction).
    # The official code selected by test-split loss; select_on_test=True selects by the RMSE on
    # the first test set instead, and results.json says so.
    config.select_on_test = False
    config.num_eval_pictures = 4  # error-map pictures of the first frames per test set at the end
    config.num_worst_pictures = 4  # and of the highest-RMSE frames (report.html shows both)
    config.num_preview_frames = 4  # validation frames previewed in TensorBoard every epoch
    return config
