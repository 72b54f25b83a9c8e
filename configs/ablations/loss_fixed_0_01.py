"""Ablation table "loss function (TransCG)",
row "L_d + 0.01 L_smooth (fixed weight)".
Paper: RMSE 0.013, REL 0.019, MAE 0.009, d1.05 90.39, d1.10 97.67, d1.25 99.86.

    python train.py --config configs/ablations/loss_fixed_0_01.py \\
        --workdir runs/ablations/loss_fixed_0_01 \\
        --config.data.manual_dir.transcg=...

Starts from configs/transcg.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import transcg


def get_config():
    config = transcg.get_config()
    config.loss.alpha = 0.01
    config.loss.beta_mode = "fixed"
    return config
