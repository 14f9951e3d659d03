"""The key-grouping objective: low where keys group patches by thing, high where they do not, and trainable."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmerge_eval.policy.key_objective import grouping_loss

THINGS = jnp.array([[-1, -1, 3, 3, 5, 5, -1, 3]])  # one view of 8 patches: background, two things


def test_keys_that_group_by_thing_score_lower_than_keys_that_do_not():
    basis = {-1: [1.0, 0, 0], 3: [0, 1.0, 0], 5: [0, 0, 1.0]}
    grouped = jnp.array([[basis[int(t)] for t in THINGS[0]]])[:, :, None, :]  # (1, 8, heads 1, 3)
    mixed = jnp.roll(grouped, 1, axis=1)  # each patch gets its neighbour's key: things no longer share keys
    assert grouping_loss(grouped, THINGS) < 0.5 * grouping_loss(mixed, THINGS)
    # the same keys with a second head: heads are averaged before the cosine, as the merge compares them
    assert grouping_loss(jnp.concatenate([grouped, grouped], axis=2), THINGS) == pytest.approx(
        float(grouping_loss(grouped, THINGS)), rel=1e-6)


def test_a_view_without_positives_adds_nothing_and_gradients_group_the_keys():
    keys = jax.random.normal(jax.random.key(0), (2, 8, 2, 4))
    things = jnp.stack([THINGS[0], jnp.arange(8)])  # the second view: every patch its own thing
    assert float(grouping_loss(keys[1:], things[1:])) == 0.0
    both, first = grouping_loss(keys, things), grouping_loss(keys[:1], things[:1])
    assert float(both) == pytest.approx(float(first), rel=1e-6)  # the mean is over patches with a positive
    step = jax.jit(lambda k: k - 0.5 * jax.grad(grouping_loss)(k, things))
    trained = keys
    for _ in range(50):
        trained = step(trained)
    assert grouping_loss(trained, things) < 0.5 * first
    assert np.isfinite(np.asarray(jax.grad(grouping_loss)(keys, things))).all()


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match=r"must agree on \(views, patches\)"):
        grouping_loss(jnp.zeros((1, 7, 1, 3)), THINGS)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        grouping_loss(jnp.ones((1, 8, 1, 3)), THINGS, temperature=0.0)
