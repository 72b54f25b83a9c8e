"""Ablation table "loss function (TransCG)",
row "L_d only".
Paper: RMSE 0.013, REL 0.019, MAE 0.009, d1.05 91.23, d1.10 97.73, d1.25 99.77.

    python train.py --config configs/ablations/loss_depth_only.py \\
        --workdir runs/ablations/loss_depth_only \\
        --config.data.manual_dir.transcg=...

Starts from configs/transcg.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import transcg


def get_config():
    config = transcg.get_config()
    config.loss.alpha = 0.0
    config.loss.beta_mode = "fixed"
    return config
