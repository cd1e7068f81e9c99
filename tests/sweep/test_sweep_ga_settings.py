"""The sweep's GA settings: kdiff.optim.ga.core.GAParams plus the sweep's own fields,
the
flat spelling of paths and TOML, and fingerprints pinned to stored sweeps.

The pinned fingerprints were computed before GASettings held a GAParams: a
stored sweep's manifest must still match. They hash ``kdiff.__version__``
too, so a version bump changes them (and restarts every stored sweep).
"""

from __future__ import annotations

import dataclasses
import tomllib

import pytest
from sweep_specs import sweep_toml

from kdiff import sweep
from kdiff.optim.ga import core as ga
from kdiff.sweep.target import FLAT_FIELDS

DEFAULT_SPEC_FINGERPRINT = (
    "f4644219b2d609475b2ff276ed501f009473de16407e5cab5e95e3961a1516f7"
)
GA_TOML_FINGERPRINT = "809e02fa56594f87ea9ca4f5d7733b6c15c29361b4c5b8ee79ff00b75bc5fdc9"
GA_TOML = sweep_toml(
    tasks=1,
    max_steps=40,
    sensor=None,
    axes=[{"path": "ga.mutation_std", "values": [5, 10]}],
    sweep={"evaluator": "ga"},
    ga={
        "population_size": 6,
        "num_elites": 1,
        "tournament_size": 2,
        "mutation_std": 7,
        "bound_mm_s": 200,
        "init_std": 3,
        "num_generations": 2,
    },
    online={"eps": 0.5, "adapt": ["avoid"]},
)


def test_the_default_spec_keeps_its_stored_fingerprint(spec):
    assert spec.fingerprint() == DEFAULT_SPEC_FINGERPRINT


def test_a_toml_ga_spec_keeps_its_stored_fingerprint():
    spec = sweep.spec_from_toml(tomllib.loads(GA_TOML))
    assert spec.fingerprint() == GA_TOML_FINGERPRINT
    assert spec.ga.params.population_size == 6 and spec.ga.init_std == 3


def test_describe_is_the_flat_record_of_the_old_settings():
    assert sweep.GASettings().describe() == {
        "mutation_std": 10.0,
        "mutation_rate": 0.1,
        "crossover_rate": 0.9,
        "blend_alpha": 0.5,
        "init_std": 10.0,
        "bound_mm_s": 300.0,
        "population_size": 16,
        "num_elites": 2,
        "tournament_size": 3,
        "num_generations": 10,
        "budget_robot_steps": 0,
        "seed": 0,
    }
    assert tuple(sweep.GASettings().describe()) == FLAT_FIELDS


def test_the_ga_fields_come_from_gaparams_and_the_bounds_from_bound_mm_s():
    s = sweep.GASettings.from_flat(mutation_rate=0.3, num_elites=1, bound_mm_s=50.0)
    assert isinstance(s.params, ga.GAParams)
    assert s.params.mutation_rate == 0.3 and s.params.num_elites == 1
    bounded = s.bounded_params()
    assert (bounded.lower, bounded.upper) == (-50.0, 50.0)
    assert bounded == dataclasses.replace(s.params, lower=-50.0, upper=50.0)


def test_flat_and_nested_paths_name_the_same_ga_field(spec):
    base = dataclasses.replace(spec.base_target(), ga=sweep.GASettings())
    for path in ("ga.mutation_std", "ga.params.mutation_std"):
        info = sweep.resolve(base, path)
        assert not info.static and info.value == 10.0
        assert sweep.set_field(base, path, 4.0).ga.params.mutation_std == 4.0
    assert sweep.resolve(base, "ga.params.population_size").static
    assert sweep.set_field(base, "ga.init_std", 2.0).ga.init_std == 2.0


@pytest.mark.parametrize(
    "build,match",
    [
        (lambda: sweep.GASettings.from_flat(mutation_rate=1.5), "ga.mutation_rate"),
        (lambda: sweep.GASettings.from_flat(mutation_std=True), "ga.mutation_std"),
        (lambda: sweep.GASettings.from_flat(num_elites=16), "ga.num_elites"),
        (lambda: sweep.GASettings(ga.GAParams(lower=-5.0)), "ga.bound_mm_s"),
        (lambda: sweep.GASettings(params=0.1), "ga.params must be a GAParams"),
    ],
)
def test_bad_ga_settings_are_rejected_by_name(build, match):
    with pytest.raises(sweep.SweepError, match=match):
        build()


def test_an_unknown_flat_field_is_refused():
    with pytest.raises(TypeError, match="no field 'lower'"):
        sweep.GASettings.from_flat(lower=-1.0)
