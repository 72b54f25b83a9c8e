"""Host-side schedules: the paper's loss-ratio rule for beta, and the optimizer with its lr steps.

Loss-ratio rule (paper, "Loss function"; docs/protocol.md 2c): with L(t) the mean unweighted smooth
loss of training epoch t, R(t) = L(t-2) / L(t-1) and beta(t) = reduced_factor * alpha when
|R(t)| < ratio_threshold, else alpha. Choices the paper leaves open, made here:

- Before two epochs of history (t = 0, 1) beta = alpha.
- ``sticky=True`` (default): the drop is a one-way switch, the reading of "when the smooth task
  is close to convergence"; ``sticky=False`` re-evaluates R every epoch.
- R < 1 (a rising smooth loss) also satisfies |R| < threshold, as the formula says.
- L(t-1) = 0 gives R = inf (not converged) unless L(t-2) = 0 too, which counts as R = 1.

``beta_mode="fixed"`` keeps beta = alpha forever (the official configs: 0.1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
import optax

from tdcnet_jax.errors import UserError
from tdcnet_jax.training import finetune

BETA_MODES = ("adaptive", "fixed")


class LossRatioScheduler:
    """Picks beta for each epoch from the history of epoch-mean smooth losses.

    Usage per epoch t: train with ``scheduler.beta``, then ``scheduler.update(mean_smooth_t)``,
    which returns the beta for epoch t + 1. State: ``state_dict()`` / ``load_state_dict()``.
    """

    def __init__(self, alpha: float = 0.1, *, mode: str = "adaptive",
                 ratio_threshold: float = 1.05, reduced_factor: float = 0.1,
                 sticky: bool = True):
        if mode not in BETA_MODES:
            raise UserError(f"schedules: beta_mode must be one of {BETA_MODES}, got {mode!r}")
        self.alpha = float(alpha)
        self.mode = mode
        self.ratio_threshold = float(ratio_threshold)
        self.reduced_factor = float(reduced_factor)
        self.sticky = bool(sticky)
        self.history: list[float] = []
        self.reduced = False

    @classmethod
    def from_config(cls, loss_config: Any) -> LossRatioScheduler:
        """From ``config.loss`` (alpha, beta_mode, ratio_threshold, reduced_factor, sticky)."""
        return cls(loss_config.alpha, mode=loss_config.beta_mode,
                   ratio_threshold=loss_config.ratio_threshold,
                   reduced_factor=loss_config.reduced_factor, sticky=loss_config.sticky)

    @property
    def beta(self) -> float:
        """The smooth-loss weight for the coming epoch."""
        return self.alpha * self.reduced_factor if self.reduced else self.alpha

    @property
    def ratio(self) -> float | None:
        """R = L(t-2) / L(t-1) from the last two recorded epochs; None before two epochs."""
        if len(self.history) < 2:
            return None
        older, newer = self.history[-2], self.history[-1]
        if newer == 0.0:
            return 1.0 if older == 0.0 else math.inf
        return older / newer

    def update(self, epoch_smooth_loss: float) -> float:
        """Records epoch t's mean unweighted smooth loss; returns beta for epoch t + 1."""
        value = float(epoch_smooth_loss)
        if not math.isfinite(value):
            raise ValueError(
                f"schedules: epoch {len(self.history)} smooth loss must be finite, got {value}"
            )
        self.history.append(value)
        if self.mode == "adaptive" and not (self.sticky and self.reduced):
            r = self.ratio
            self.reduced = r is not None and abs(r) < self.ratio_threshold
        return self.beta

    def state_dict(self) -> dict[str, Any]:
        return {"history": list(self.history), "reduced": bool(self.reduced)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.history = [float(x) for x in state["history"]]
        self.reduced = bool(state["reduced"])


def lr_schedule(lr: float, milestones: Sequence[int], gamma: float,
                steps_per_epoch: int, warmup_steps: int = 0) -> optax.Schedule:
    """PyTorch MultiStepLR stepped per epoch, as a function of the optimizer step.

    Optimizer step s belongs to 0-based epoch e = s // steps_per_epoch and gets
    lr * gamma ** (number of milestones <= e), times min(1, (s + 1) / warmup_steps) with a
    linear warm-up (``warmup_steps`` > 0: the first update gets lr / warmup_steps).
    """
    if steps_per_epoch < 1:
        raise UserError(f"schedules: steps_per_epoch must be >= 1, got {steps_per_epoch}")
    boundaries: dict[int, float] = {}
    for m in milestones:
        step = int(m) * steps_per_epoch
        boundaries[step] = boundaries.get(step, 1.0) * gamma
    steps = optax.piecewise_constant_schedule(lr, boundaries)
    warmup = int(warmup_steps)
    if warmup <= 0:
        return steps

    def schedule(step):
        return steps(step) * jnp.minimum(1.0, (step + 1) / warmup)

    return schedule


def create_optimizer(optim_config: Any, steps_per_epoch: int,
                     trainable: Sequence[str] | None = None
                     ) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """AdamW as PyTorch runs it, with the step-decay lr schedule.

    optim_config: ``config.optim`` (lr, weight_decay, b1, b2, eps, lr_milestones, lr_gamma).
    PyTorch AdamW: p <- p - lr * (m_hat / (sqrt(v_hat) + eps) + wd * p), decay on every
    parameter (no mask), eps outside the square root. optax.adamw matches it once weight_decay
    is set explicitly (optax's own default is 1e-4, PyTorch's 0.01).
    ``optim_config.warmup_steps`` (absent: 0) warms the lr up linearly. ``trainable``: the
    top-level parameter scopes updated (``finetune.partial_optimizer``); None: all.
    Returns (tx, schedule); schedule(step) is the lr applied at optimizer step ``step``.
    """
    schedule = lr_schedule(optim_config.lr, optim_config.lr_milestones, optim_config.lr_gamma,
                           steps_per_epoch, int(optim_config.get("warmup_steps", 0)))
    tx = optax.adamw(learning_rate=schedule, b1=optim_config.b1, b2=optim_config.b2,
                     eps=optim_config.eps, eps_root=0.0, weight_decay=optim_config.weight_decay)
    if trainable is not None:
        tx = finetune.partial_optimizer(tx, trainable)
    return tx, schedule
