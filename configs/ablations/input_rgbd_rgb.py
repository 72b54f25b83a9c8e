"""Ablation table "dual-branch input selection (ClearGrasp Real-novel)",
row "RGB-D / RGB".
Paper: RMSE 0.013, REL 0.018, MAE 0.01.

    python train.py --config configs/ablations/input_rgbd_rgb.py \\
        --workdir runs/ablations/input_rgbd_rgb \\
        --config.data.manual_dir.cleargrasp=... --config.data.manual_dir.omniverse_object=...

Starts from configs/cleargrasp_ood.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import cleargrasp_ood


def get_config():
    config = cleargrasp_ood.get_config()
    config.model.input_a = "rgbd"
    config.model.input_b = "rgb"
    return config
