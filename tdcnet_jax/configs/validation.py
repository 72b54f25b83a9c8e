"""Checks an experiment config before any work: one line naming the field and what is expected.

    validation.validate(config)        # raises ConfigError (a ValueError)

Only the fields a config has are checked (a config built for evaluation may lack the training
ones). Unknown fields never reach this point: with ``lock_config=True`` ml_collections refuses
``--config.batchsize=4`` while parsing the flags, with its own "Did you mean ..." suggestion,
which ``cli.flag_error_line`` keeps on one line.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from tdcnet_jax.errors import UserError

MIN_IMAGE_SIDE = 16  # the model pads to multiples of 16; a side below one patch has no content


class ConfigError(UserError):
    """A config value of the wrong type or out of range (the message names the field)."""


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _int_at_least(low: int) -> Callable[[Any], str | None]:
    def check(value):
        if not _is_int(value) or value < low:
            return f"expected an integer >= {low}"
        return None
    return check


def _number(low: float | None = None, high: float | None = None, *, low_open: bool = False,
            high_open: bool = False) -> Callable[[Any], str | None]:
    def check(value):
        inside = _is_number(value) and (
            low is None or (value > low if low_open else value >= low)) and (
            high is None or (value < high if high_open else value <= high))
        if inside:
            return None
        left = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        right = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
        return "expected a finite number " + " and ".join(x for x in (left, right) if x)
    return check


def _one_of(*choices: str) -> Callable[[Any], str | None]:
    def check(value):
        return None if value in choices else f"expected one of {', '.join(choices)}"
    return check


def _ints(length: int | None, low: int, ascending: bool = False
          ) -> Callable[[Any], str | None]:
    def check(value):
        ok = isinstance(value, Sequence) and not isinstance(value, str) and \
            all(_is_int(v) and v >= low for v in value) and \
            (length is None or len(value) == length) and \
            (not ascending or list(value) == sorted(value))
        if ok:
            return None
        what = f"{length} integers" if length else "integers"
        return f"expected {what} >= {low}" + (", ascending" if ascending else "")
    return check


def _subset_of(*choices: str) -> Callable[[Any], str | None]:
    def check(value):
        names = [v.strip() for v in value.split(",")] if isinstance(value, str) else None
        if names is None or any(n not in choices for n in names if n) or (
                len([n for n in names if n]) != len({n for n in names if n})):
            return f"expected a comma-separated subset of {','.join(choices)} (or '')"
        return None
    return check


_CHECKS: dict[str, Callable[[Any], str | None]] = {
    "seed": _int_at_least(0),
    "batch_size": _int_at_least(1),
    "eval_batch_size": _int_at_least(1),
    "num_epochs": _int_at_least(1),
    "log_every_steps": _int_at_least(1),
    "checkpoint_every_steps": _int_at_least(1),
    "keep_checkpoints": _int_at_least(1),
    "num_eval_pictures": _int_at_least(0),
    "num_worst_pictures": _int_at_least(0),
    "eval_baselines": _subset_of("raw_depth", "inpainted_raw_depth"),
    "eval_protocol": _one_of("official", "full"),
    "cpu_train_schedule": _one_of("auto", "default", "memory_optimized"),
    "data.image_size": _ints(2, MIN_IMAGE_SIDE),
    "data.depth_min": _number(0.0),
    "data.depth_max": _number(0.0, low_open=True),
    "data.depth_norm": _number(0.0, low_open=True),
    "data.val_fraction": _number(0.0, 1.0, high_open=True),
    "data.num_workers": _int_at_least(0),
    "data.prefetch": _int_at_least(1),
    "data.read_threads": _int_at_least(1),
    "data.rgb_aug_prob": _number(0.0, 1.0),
    "data.rotation_deg": _number(0.0, 180.0),
    "data.synthetic.num_scenes": _int_at_least(1),
    "data.synthetic.seed": _int_at_least(0),
    "optim.lr": _number(0.0, low_open=True),
    "optim.weight_decay": _number(0.0),
    "optim.b1": _number(0.0, 1.0, high_open=True),
    "optim.b2": _number(0.0, 1.0, high_open=True),
    "optim.eps": _number(0.0, low_open=True),
    "optim.lr_gamma": _number(0.0, low_open=True),
    "optim.lr_milestones": _ints(None, 0, ascending=True),
    "optim.warmup_steps": _int_at_least(0),
    "finetune.batch_norm": _one_of("update", "frozen"),
    "finetune.beta": _one_of("restart", "continue"),
    "loss.depth_loss": _one_of("l2", "l1", "huber"),
    "loss.huber_k": _number(0.0, low_open=True),
    "loss.outside_weight": _number(0.0),
    "loss.alpha": _number(0.0),
    "loss.beta_mode": _one_of("adaptive", "fixed"),
    "loss.ratio_threshold": _number(0.0, low_open=True),
    "loss.reduced_factor": _number(0.0, 1.0, low_open=True),
    "model.embed_dim": _int_at_least(1),
    "model.decoder_features": _int_at_least(1),
    "model.branches.swin.window_size": _int_at_least(1),
    "model.branches.swin.depths": _ints(None, 1),
    "model.branches.swin.num_heads": _ints(None, 1),
    "model.branches.swin.drop_path_rate": _number(0.0, 1.0, high_open=True),
    "model.branches.cnn.stem_features": _int_at_least(1),
    "model.branches.cnn.blocks_per_stage": _ints(None, 1),
}


def _lookup(config: Any, dotted: str) -> tuple[bool, Any]:
    node = config
    for part in dotted.split("."):
        try:
            if part not in node:
                return False, None
            node = node[part]
        except TypeError:
            return False, None
    return True, node


def _show(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return repr(value) if isinstance(value, str) else str(value)


def validate(config: Any) -> None:
    """Raises ConfigError for the first field out of range (fields the config lacks pass)."""
    for dotted, check in _CHECKS.items():
        present, value = _lookup(config, dotted)
        if not present:
            continue
        problem = check(value)
        if problem:
            raise ConfigError(f"--config.{dotted}={_show(value)}: {problem}")
    present_min, depth_min = _lookup(config, "data.depth_min")
    present_max, depth_max = _lookup(config, "data.depth_max")
    if present_min and present_max and depth_min >= depth_max:
        raise ConfigError(f"--config.data.depth_min={depth_min:g} is not below "
                          f"--config.data.depth_max={depth_max:g}")
    present_d, depths = _lookup(config, "model.branches.swin.depths")
    present_h, heads = _lookup(config, "model.branches.swin.num_heads")
    if present_d and present_h and len(depths) != len(heads):
        raise ConfigError(f"--config.model.branches.swin.num_heads={_show(heads)}: expected one "
                          f"head count per stage of --config.model.branches.swin.depths="
                          f"{_show(depths)}")

