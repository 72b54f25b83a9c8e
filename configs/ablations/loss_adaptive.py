"""Ablation table "loss function (TransCG)",
row "ours (adaptive loss-ratio rule, alpha 0.1)".
Paper: RMSE 0.012, REL 0.017, MAE 0.008, d1.05 92.25, d1.10 97.86, d1.25 99.84.

    python train.py --config configs/ablations/loss_adaptive.py \\
        --workdir runs/ablations/loss_adaptive \\
        --config.data.manual_dir.transcg=...

Starts from configs/transcg.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import transcg


def get_config():
    config = transcg.get_config()
    config.loss.alpha = 0.1
    config.loss.beta_mode = "adaptive"
    return config
