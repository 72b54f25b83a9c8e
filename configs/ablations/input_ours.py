"""Ablation table "dual-branch input selection (ClearGrasp Real-novel)",
row "ours (depth / RGB-D)".
Paper: RMSE 0.011, REL 0.015, MAE 0.008.

    python train.py --config configs/ablations/input_ours.py \\
        --workdir runs/ablations/input_ours \\
        --config.data.manual_dir.cleargrasp=... --config.data.manual_dir.omniverse_object=...

Starts from configs/cleargrasp_ood.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import cleargrasp_ood


def get_config():
    config = cleargrasp_ood.get_config()
    # The experiment's own settings are this row.
    return config
