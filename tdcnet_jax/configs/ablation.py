"""The paper's ablation rows, one table: ``--config configs/ablation.py:<row>``.

    python train.py --config configs/ablation.py:backbone_cnn_cnn \\
        --workdir runs/ablations/backbone_cnn_cnn \\
        --config.data.manual_dir.cleargrasp=... --config.data.manual_dir.omniverse_object=...

Each row starts from its table's base config (configs/cleargrasp_ood.py for the backbone and
input tables, configs/transcg.py for the fusion and loss tables: their data, recipe and test
sets) and changes only what the row varies: model options (``TDCNet``'s docstring maps them to
the paper) or the smooth-loss rule. ``ROWS[name].paper`` holds the paper's figures for the row.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

import ml_collections

from tdcnet_jax.errors import UserError

BACKBONE = "dual-branch backbone selection (ClearGrasp Real-novel)"
INPUT = "dual-branch input selection (ClearGrasp Real-novel)"
FUSION = "MFFM module (TransCG)"
LOSS = "loss function (TransCG)"
BASES = {BACKBONE: "cleargrasp_ood", INPUT: "cleargrasp_ood", FUSION: "transcg",
         LOSS: "transcg"}


@dataclasses.dataclass(frozen=True)
class Row:
    table: str
    row: str
    paper: str  # the paper's figures for the row
    model: dict[str, Any] = dataclasses.field(default_factory=dict)
    loss: dict[str, Any] = dataclasses.field(default_factory=dict)


ROWS = {
    "backbone_ours": Row(BACKBONE, "ours (CNN on depth + Swin on RGB-D)",
                         "RMSE 0.011, REL 0.015, MAE 0.008"),
    "backbone_cnn_cnn": Row(BACKBONE, "CNN + CNN", "RMSE 0.017, REL 0.03, MAE 0.018",
                            dict(backbone_a="cnn", backbone_b="cnn")),
    "backbone_swin_swin": Row(BACKBONE, "Swin + Swin", "RMSE 0.012, REL 0.016, MAE 0.009",
                              dict(backbone_a="swin", backbone_b="swin")),
    "backbone_swin_depth_cnn_rgbd": Row(BACKBONE, "Swin on depth + CNN on RGB-D",
                                        "RMSE 0.013, REL 0.018, MAE 0.01",
                                        dict(backbone_a="swin", backbone_b="cnn")),
    "input_ours": Row(INPUT, "ours (depth / RGB-D)", "RMSE 0.011, REL 0.015, MAE 0.008"),
    "input_rgbd_rgbd": Row(INPUT, "RGB-D / RGB-D", "RMSE 0.012, REL 0.017, MAE 0.009",
                           dict(input_a="rgbd", input_b="rgbd")),
    "input_depth_rgb": Row(INPUT, "depth / RGB", "RMSE 0.021, REL 0.033, MAE 0.017",
                           dict(input_a="depth", input_b="rgb")),
    "input_rgbd_rgb": Row(INPUT, "RGB-D / RGB", "RMSE 0.013, REL 0.018, MAE 0.01",
                          dict(input_a="rgbd", input_b="rgb")),
    "fusion_mffm": Row(FUSION, "MFFM (ours, official form)", "RMSE 0.013, REL 0.018, MAE 0.008, "
                       "d1.05 91.54, d1.10 97.88, d1.25 99.81", dict(fusion="mffm")),
    "fusion_ffm": Row(FUSION, "FFM of ToDE-Trans", "RMSE 0.014, REL 0.019, MAE 0.008, "
                      "d1.05 91.03, d1.10 97.24, d1.25 99.74", dict(fusion="ffm")),
    "fusion_none": Row(FUSION, "no multi-scale fusion (F_fuse = F_add)", "RMSE 0.014, REL 0.02, "
                       "MAE 0.009, d1.05 89.73, d1.10 97.1, d1.25 99.78", dict(fusion="none")),
    "loss_adaptive": Row(LOSS, "ours (adaptive loss-ratio rule, alpha 0.1)",
                         "RMSE 0.012, REL 0.017, MAE 0.008, d1.05 92.25, d1.10 97.86, "
                         "d1.25 99.84", loss=dict(alpha=0.1, beta_mode="adaptive")),
    "loss_fixed_0_1": Row(LOSS, "L_d + 0.1 L_smooth (fixed weight)",
                          "RMSE 0.013, REL 0.018, MAE 0.008, d1.05 91.24, d1.10 97.78, "
                          "d1.25 99.81", loss=dict(alpha=0.1, beta_mode="fixed")),
    "loss_fixed_0_01": Row(LOSS, "L_d + 0.01 L_smooth (fixed weight)",
                           "RMSE 0.013, REL 0.019, MAE 0.009, d1.05 90.39, d1.10 97.67, "
                           "d1.25 99.86", loss=dict(alpha=0.01, beta_mode="fixed")),
    "loss_depth_only": Row(LOSS, "L_d only", "RMSE 0.013, REL 0.019, MAE 0.009, d1.05 91.23, "
                           "d1.10 97.73, d1.25 99.77", loss=dict(alpha=0.0, beta_mode="fixed")),
}


def get_config(row: str = "") -> ml_collections.ConfigDict:
    if row not in ROWS:
        raise UserError(f"configs/ablation.py:{row}: expected one of {sorted(ROWS)}")
    entry = ROWS[row]
    config = importlib.import_module(f"tdcnet_jax.configs.{BASES[entry.table]}").get_config()
    config.model.update(entry.model)
    config.loss.update(entry.loss)
    return config
