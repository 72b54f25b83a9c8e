"""Ablation table "dual-branch backbone selection (ClearGrasp Real-novel)",
row "Swin + Swin".
Paper: RMSE 0.012, REL 0.016, MAE 0.009.

    python train.py --config configs/ablations/backbone_swin_swin.py \\
        --workdir runs/ablations/backbone_swin_swin \\
        --config.data.manual_dir.cleargrasp=... --config.data.manual_dir.omniverse_object=...

Starts from configs/cleargrasp_ood.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import cleargrasp_ood


def get_config():
    config = cleargrasp_ood.get_config()
    config.model.backbone_a = "swin"
    config.model.backbone_b = "swin"
    return config
