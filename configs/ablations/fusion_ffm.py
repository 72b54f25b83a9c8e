"""Ablation table "MFFM module (TransCG)",
row "FFM of ToDE-Trans".
Paper: RMSE 0.014, REL 0.019, MAE 0.008, d1.05 91.03, d1.10 97.24, d1.25 99.74.

    python train.py --config configs/ablations/fusion_ffm.py \\
        --workdir runs/ablations/fusion_ffm \\
        --config.data.manual_dir.transcg=...

Starts from configs/transcg.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import transcg


def get_config():
    config = transcg.get_config()
    config.model.fusion = "ffm"
    return config
