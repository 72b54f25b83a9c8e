"""Loss-ratio beta rule, the step-decay lr schedule and AdamW against hand computations."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from configs.default import get_config
from tdcnet_jax.training import schedules

ALPHA = 0.1
LOW = 0.1 * ALPHA


def _betas(curve, **kwargs):
    """The beta used in every epoch: epoch 0 gets the initial beta, epoch t+1 update(L(t))."""
    s = schedules.LossRatioScheduler(ALPHA, **kwargs)
    betas = [s.beta]
    for value in curve:
        betas.append(s.update(value))
    return betas


def test_converging_curve_sticky_and_not():
    # R(2) = 1/0.5 = 2, R(3) = 0.5/0.45 = 1.11, R(4) = 0.45/0.44 = 1.023 < 1.05 -> drop;
    # then the loss jumps (R(5) = 0.44/0.2 = 2.2).
    curve = [1.0, 0.5, 0.45, 0.44, 0.2]
    assert _betas(curve) == [ALPHA, ALPHA, ALPHA, ALPHA, LOW, LOW]
    assert _betas(curve, sticky=False) == [ALPHA, ALPHA, ALPHA, ALPHA, LOW, ALPHA]


def test_oscillating_curve():
    # R = 1/1.2 = 0.83, 1.2/0.9 = 1.33, 0.9/1.1 = 0.82, 1.1/0.8 = 1.375: a rising loss
    # (R < 1) also satisfies |R| < 1.05.
    curve = [1.0, 1.2, 0.9, 1.1, 0.8]
    assert _betas(curve, sticky=False) == [ALPHA, ALPHA, LOW, ALPHA, LOW, ALPHA]
    assert _betas(curve) == [ALPHA, ALPHA, LOW, LOW, LOW, LOW]


def test_too_short_history_keeps_alpha():
    assert _betas([]) == [ALPHA]
    assert _betas([0.3]) == [ALPHA, ALPHA]
    assert _betas([0.3, 0.3]) == [ALPHA, ALPHA, LOW]  # R = 1 once two epochs exist


def test_fixed_mode_and_custom_threshold():
    assert _betas([1.0, 1.0, 1.0], mode="fixed") == [ALPHA] * 4
    # threshold 1.5 and factor 0.5: R(2) = 1.4 < 1.5 -> 0.05.
    assert _betas([1.4, 1.0], ratio_threshold=1.5, reduced_factor=0.5) == [ALPHA, ALPHA, 0.05]


def test_zero_losses_and_non_finite_input():
    assert _betas([0.5, 0.0], sticky=False) == [ALPHA, ALPHA, ALPHA]  # R = inf
    assert _betas([0.0, 0.0], sticky=False) == [ALPHA, ALPHA, LOW]  # 0 / 0 counts as R = 1
    s = schedules.LossRatioScheduler(ALPHA)
    with pytest.raises(ValueError, match="epoch 0 smooth loss must be finite"):
        s.update(float("nan"))


def test_state_dict_round_trip_resumes_identically():
    curve = [1.0, 0.9, 1.3, 0.7, 0.69, 2.0]
    full = _betas(curve, sticky=False)
    a = schedules.LossRatioScheduler(ALPHA, sticky=False)
    for value in curve[:3]:
        a.update(value)
    b = schedules.LossRatioScheduler(ALPHA, sticky=False)
    b.load_state_dict(a.state_dict())
    assert b.beta == full[3]
    assert [b.update(x) for x in curve[3:]] == full[4:]


def test_from_config_and_bad_mode():
    cfg = get_config().loss
    s = schedules.LossRatioScheduler.from_config(cfg)
    assert (s.alpha, s.mode, s.sticky, s.ratio_threshold, s.reduced_factor) == (
        0.1, "adaptive", True, 1.05, 0.1)
    with pytest.raises(ValueError, match="beta_mode must be one of"):
        schedules.LossRatioScheduler(ALPHA, mode="cosine")


def test_lr_step_decay_at_epoch_milestones():
    sched = schedules.lr_schedule(1e-3, (2, 4), 0.1, steps_per_epoch=3)
    got = [float(sched(s)) for s in range(18)]
    # 0-based epoch e = s // 3 gets 1e-3 * 0.1 ** #{m <= e}: epochs 0-1, 2-3, 4-5.
    expected = [1e-3] * 6 + [1e-4] * 6 + [1e-5] * 6
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def _optim_config(**overrides):
    cfg = ml_collections.ConfigDict(dict(get_config().optim))
    cfg.update(overrides)
    return cfg


def test_adamw_two_steps_equal_hand_computed_pytorch_update():
    cfg = _optim_config(lr=0.01, weight_decay=0.01, b1=0.9, b2=0.999, eps=1e-8)
    tx, _ = schedules.create_optimizer(cfg, steps_per_epoch=100)
    params = {"a": jnp.array([1.0, -2.0, 0.5]), "b": {"c": jnp.array([[3.0, 0.0], [-1.0, 2.0]])}}
    grads = [
        {"a": jnp.array([0.1, -0.3, 2.0]), "b": {"c": jnp.array([[1e-3, 0.5], [-0.2, 0.0]])}},
        {"a": jnp.array([-0.2, 0.1, 1.0]), "b": {"c": jnp.array([[0.4, -0.5], [0.3, 1e-4]])}},
    ]
    opt_state = tx.init(params)
    p = params
    for g in grads:
        updates, opt_state = tx.update(g, opt_state, p)
        p = optax.apply_updates(p, updates)

    # PyTorch AdamW, float64: p *= 1 - lr wd; m, v moments; p -= lr m_hat / (sqrt(v_hat) + eps).
    def leaves(tree):
        return [np.asarray(x, np.float64) for x in jax.tree.leaves(tree)]

    ref = leaves(params)
    m = [np.zeros_like(x) for x in ref]
    v = [np.zeros_like(x) for x in ref]
    for t, g in enumerate(grads, start=1):
        for i, gi in enumerate(leaves(g)):
            ref[i] = ref[i] * (1 - cfg.lr * cfg.weight_decay)
            m[i] = cfg.b1 * m[i] + (1 - cfg.b1) * gi
            v[i] = cfg.b2 * v[i] + (1 - cfg.b2) * gi * gi
            m_hat = m[i] / (1 - cfg.b1**t)
            v_hat = v[i] / (1 - cfg.b2**t)
            ref[i] = ref[i] - cfg.lr * m_hat / (np.sqrt(v_hat) + cfg.eps)
    for got, want in zip(leaves(p), ref):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_adamw_matches_torch_adamw_defaults(torch_module):
    torch = torch_module
    cfg = _optim_config()  # lr 1e-3, weight decay 0.01: what torch.optim.AdamW(lr=) runs
    tx, _ = schedules.create_optimizer(cfg, steps_per_epoch=10)
    rng = np.random.default_rng(0)
    w0 = rng.normal(size=(4, 3)).astype(np.float32)
    gs = [rng.normal(size=(4, 3)).astype(np.float32) for _ in range(3)]
    w = torch.tensor(w0, requires_grad=True)
    opt = torch.optim.AdamW([w], lr=cfg.lr)
    params, state = jnp.asarray(w0), tx.init(jnp.asarray(w0))
    for g in gs:
        w.grad = torch.tensor(g)
        opt.step()
        updates, state = tx.update(jnp.asarray(g), state, params)
        params = optax.apply_updates(params, updates)
    np.testing.assert_allclose(np.asarray(params), w.detach().numpy(), rtol=1e-6, atol=1e-7)
