"""Ablation table "MFFM module (TransCG)",
row "MFFM (ours, official form)".
Paper: RMSE 0.013, REL 0.018, MAE 0.008, d1.05 91.54, d1.10 97.88, d1.25 99.81.

    python train.py --config configs/ablations/fusion_mffm.py \\
        --workdir runs/ablations/fusion_mffm \\
        --config.data.manual_dir.transcg=...

Starts from configs/transcg.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import transcg


def get_config():
    config = transcg.get_config()
    config.model.fusion = "mffm"
    return config
