"""Ablation table "dual-branch backbone selection (ClearGrasp Real-novel)",
row "Swin on depth + CNN on RGB-D".
Paper: RMSE 0.013, REL 0.018, MAE 0.01.

    python train.py --config configs/ablations/backbone_swin_depth_cnn_rgbd.py \\
        --workdir runs/ablations/backbone_swin_depth_cnn_rgbd \\
        --config.data.manual_dir.cleargrasp=... --config.data.manual_dir.omniverse_object=...

Starts from configs/cleargrasp_ood.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import cleargrasp_ood


def get_config():
    config = cleargrasp_ood.get_config()
    config.model.backbone_a = "swin"
    config.model.backbone_b = "cnn"
    return config
