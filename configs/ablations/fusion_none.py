"""Ablation table "MFFM module (TransCG)",
row "no multi-scale fusion (F_fuse = F_add)".
Paper: RMSE 0.014, REL 0.02, MAE 0.009, d1.05 89.73, d1.10 97.1, d1.25 99.78.

    python train.py --config configs/ablations/fusion_none.py \\
        --workdir runs/ablations/fusion_none \\
        --config.data.manual_dir.transcg=...

Starts from configs/transcg.py (its data, recipe and test sets) and changes only what the row
varies.
"""

from configs import transcg


def get_config():
    config = transcg.get_config()
    config.model.fusion = "none"
    return config
