"""Every configs/ablations/ file builds its variant and trains a few steps (tiny widths, the
built-in synthetic data in place of the experiment's datasets)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import REPO_ROOT, run_python

ABLATIONS = sorted(p.stem for p in (REPO_ROOT / "configs" / "ablations").glob("[a-z]*.py"))

SCRIPT = """
import importlib, json, pathlib, sys
import jax
import numpy as np
import pytest
sys.path.insert(0, {repo!r})
from tdcnet_jax import checkpointing, convert, trainer
from tdcnet_jax.models import create_model

report = {{}}
for name in {names!r}:
    config = importlib.import_module("configs.ablations." + name).get_config()
    wanted = {{k: config.model[k] for k in ("backbone_a", "input_a", "backbone_b", "input_b",
                                           "fusion", "mffm_variant")}}
    loss = dict(config.loss)
    config.model.update(embed_dim=8, depths=(1, 1, 1, 1), num_heads=(1, 1, 1, 1), window_size=4,
                        decoder_features=16, stem_features=8, resnet_blocks=(1, 1, 1, 1))
    config.data.update(train="synthetic_transparent:train", eval="synthetic_transparent:test",
                       data_dir={data_dir!r}, image_size=(32, 32), num_workers=0,
                       val_fraction=0.0)
    config.data.synthetic.update(num_scenes=8, seed=3)
    config.update(batch_size=2, eval_batch_size=2, log_every_steps=1)
    workdir = pathlib.Path({tmp!r}) / name
    trainer.train_and_evaluate(config, workdir, max_steps=2)
    steps = [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines()]
    model, variables, saved = checkpointing.load(workdir)
    abstract = convert.abstract_variables(create_model(config.model))
    report[name] = {{
        "wanted": wanted, "loss": loss,
        "saved": {{k: saved["model"][k] for k in wanted}},
        "saved_loss": saved["loss"],
        "losses": [s["train/loss"] for s in steps if "train/loss" in s],
        "skipped": [s["train/skipped"] for s in steps if "train/skipped" in s],
        "grad_norms": [s["train/grad_norm"] for s in steps if "train/grad_norm" in s],
        "betas": [s["train/beta"] for s in steps if "train/beta" in s],
        "scopes": sorted(variables["params"]),
        "matches_structure": jax.tree.structure(variables["params"])
                             == jax.tree.structure(abstract["params"]),
    }}
print("REPORT" + json.dumps(report))
"""


def test_every_ablation_config_trains_a_few_steps(synthetic_tfds, tmp_path):
    assert len(ABLATIONS) == 15  # 4 backbone + 4 input + 3 fusion + 4 loss rows
    # Lower XLA optimization: these programs run two tiny steps, compile time dominates.
    proc = run_python(SCRIPT.format(repo=str(REPO_ROOT), names=ABLATIONS,
                                    data_dir=str(synthetic_tfds), tmp=str(tmp_path)),
                      env={"XLA_FLAGS": "--xla_backend_optimization_level=0"}, timeout=1800)
    report = json.loads(proc.stdout.split("REPORT", 1)[1])
    assert sorted(report) == ABLATIONS
    for name, r in report.items():
        assert r["saved"] == r["wanted"], name  # the variant is what was trained and saved
        assert r["saved_loss"]["alpha"] == r["loss"]["alpha"], name
        assert r["saved_loss"]["beta_mode"] == r["loss"]["beta_mode"], name
        assert len(r["losses"]) == 2 and all(np.isfinite(r["losses"])), name
        assert r["skipped"] == [0.0, 0.0] and all(g > 0 for g in r["grad_norms"]), name
        assert r["betas"] == pytest.approx([r["loss"]["alpha"]] * 2), name
        assert r["matches_structure"], name
    # The structure follows the options (CNN branches are "resnet*", Swin ones "swin*").
    assert report["backbone_cnn_cnn"]["scopes"][:4] == ["decoder", "final", "fusion",
                                                        "resnet_a"]
    assert "swin_a" in report["backbone_swin_swin"]["scopes"]
    assert "fusion" not in report["fusion_none"]["scopes"]
    assert "fusion" not in report["fusion_ffm"]["scopes"]
    assert report["loss_depth_only"]["betas"] == [0.0, 0.0]
    assert report["loss_fixed_0_01"]["betas"] == pytest.approx([0.01, 0.01])

