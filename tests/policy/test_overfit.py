"""A small FoAR-family policy overfits one fixed synthetic batch, and its samples land on the targets.

``foar_3dcls`` has every FoAR part but the image ResNet (point and force transformers, fusion gated by
a learned phi, BCE): the tiny preset with a wider action head (the tiny head, 16/32 channels, is too
small to memorize chunks to this precision in a test's budget).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import policy as policy_lib
from foarjax.policy.synthetic import synthetic_batch
from foarjax.training.step import TrainConfig, init_train_state, make_train_step

STEPS = 2000


@pytest.mark.slow  # 2 000 train steps of the tiny FoAR (~3 min on a 2-core CPU)
def test_overfit_fixed_batch_and_sample_near_target():
    name = "foar_3dcls"
    cfg = dataclasses.replace(policy_lib.policy_preset("tiny", name), head_down_dims=(64, 128),
                              head_step_embed_dim=32)
    pol = policy_lib.get(name)
    batch = synthetic_batch(jax.random.PRNGKey(0), cfg, 4, 256)
    batch["contact"] = jnp.asarray([1.0, 0.0, 1.0, 0.0])
    # cosine decay to zero over the run: the last steps refine the fit at a small learning rate
    train_cfg = TrainConfig(lr=1e-3, warmup_steps=0, total_steps=STEPS, batch_size=4)
    # Jitted, the init and the gradient below compile as one program each; run op by op they compile
    # every op separately (about a minute on 2 CPU cores).
    state = jax.jit(lambda: init_train_state(pol, cfg, train_cfg))()

    # phi is not detached: the action loss alone (alpha = 0) reaches the contact predictor.
    no_bce = dataclasses.replace(cfg, alpha=0.0)

    def action_loss(params):
        return pol.loss(params, state.model_state, no_bce, batch, jax.random.PRNGKey(3))[0]

    grads = jax.jit(jax.grad(action_loss))(state.params)
    predictor_grad = sum(float(jnp.sum(jnp.abs(g))) for g in jax.tree_util.tree_leaves(grads["contact_predictor"]))
    assert predictor_grad > 0.0

    step = jax.jit(make_train_step(pol, cfg, train_cfg))

    def run(state, _):
        state, metrics = step(state, batch)
        return state, metrics["loss"]

    state, losses = jax.lax.scan(run, state, None, length=STEPS)
    losses = np.asarray(losses)
    first, last = losses[:20].mean(), losses[-100:].mean()
    assert last < first / 10, (first, last)

    obs = {k: v for k, v in batch.items() if k not in ("action", "contact")}
    phi, actions = pol.sample(state.params, state.model_state, cfg, obs, jax.random.PRNGKey(5))
    actions, targets = np.asarray(actions), np.asarray(batch["action"])
    error = np.abs(actions - targets).mean()
    spread = np.abs(targets - targets.mean(0)).mean()
    # Near the target: every sample is closest to its own observation's chunk among the batch's chunks,
    # and clearly closer than the batch mean is (predicting the mean, i.e. ignoring the observation,
    # gives an error equal to ``spread``). The 4-sample DDIM samples keep some error at this size.
    distances = np.abs(actions[:, None] - targets[None]).mean(axis=(2, 3))
    print(f"sample error {error:.4f}, spread {spread:.4f}, loss {first:.3f} -> {last:.4f}")
    np.testing.assert_array_equal(distances.argmin(axis=1), np.arange(len(targets)))
    assert error < 0.75 * spread, (error, spread)
    np.testing.assert_array_equal(np.asarray(phi) > 0.5, np.asarray(batch["contact"]) > 0.5)
