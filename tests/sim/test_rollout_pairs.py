"""kdiff.sim.rollout_pairs: robot i runs scenario i with set i, as it would alone."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import sim
from kdiff.model.controllers import Conclusions

CFG = kdiff.preset("paper", max_steps=60)


def _sets(n):
    base = Conclusions.of(CFG.controller)
    noise = jax.random.normal(jax.random.key(0), (n,) + base.avoid.shape)
    return Conclusions(avoid=base.avoid + 10.0 * noise, goal=None)


def test_each_pair_is_bit_for_bit_the_population_run_of_its_scenario():
    scenarios = kdiff.random_scenarios(jax.random.key(1), 3, num_obstacles=(1, 1))
    sets = _sets(6)
    pairs_sc = jax.tree_util.tree_map(lambda a: jnp.repeat(a, 2, axis=0), scenarios)
    traj, metrics = sim.rollout_pairs(CFG, pairs_sc, sets)
    for i in range(6):
        one = jax.tree_util.tree_map(lambda a, i=i: a[i // 2 : i // 2 + 1], scenarios)
        # Set i among a population (>1 sets) on its scenario, as the GA runs it.
        pop = Conclusions(avoid=sets.avoid[jnp.array([i, (i + 1) % 6])], goal=None)
        t_alone, m_alone = sim.rollout_batch(CFG, one, pop)
        np.testing.assert_array_equal(
            metrics.path_length_mm[i], m_alone.path_length_mm[0, 0]
        )
        np.testing.assert_array_equal(traj.poses[i], t_alone.poses[0, 0])


def test_mismatched_batches_are_refused():
    scenarios = kdiff.random_scenarios(jax.random.key(1), 3, num_obstacles=(1, 1))
    with pytest.raises(ValueError, match="got 3 scenarios and 4 conclusion sets"):
        sim.rollout_pairs(CFG, scenarios, _sets(4))
