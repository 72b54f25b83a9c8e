"""Ablation table "dual-branch backbone selection (ClearGrasp Real-novel)",
row "CNN + CNN".
Paper: RMSE 0.017, REL 0.03, MAE 0.018.

    python train.py --config configs/ablations/backbone_cnn_cnn.py \\
        --workdir runs/ablations/backbone_cnn_cnn \\
        --config.data.manual_dir.cleargrasp=... --config.data.manual_dir.omniverse_object=...

Starts from configs/cleargrasp_ood.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import cleargrasp_ood


def get_config():
    config = cleargrasp_ood.get_config()
    config.model.backbone_a = "cnn"
    config.model.backbone_b = "cnn"
    return config
