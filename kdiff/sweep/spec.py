"""The sweep specification: what to vary, over which scenarios, evaluated how.

A :class:`SweepSpec` is validated completely when it is built
(:func:`kdiff.sweep.spec_checks.validate_spec`), so a bad sweep fails before
anything is traced or run. :meth:`SweepSpec.fingerprint` hashes everything
that determines the table (not the chunking or the devices); the chunk store
uses it to refuse another sweep's rows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np

from kdiff import config as config_mod
from kdiff.config import Config
from kdiff.sweep.designs import Axis
from kdiff.sweep.paths import resolve
from kdiff.sweep.spec_checks import validate_spec
from kdiff.sweep.target import GASettings, OnlineSettings, SweepTarget
from kdiff.world.scenario import Scenario


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A whole sweep: what to vary, over which scenarios, evaluated how.

    Attributes:
        config: the base configuration.
        scenarios: a batched :class:`Scenario` (leading axis S).
        axes: the swept fields.
        method: the design, ``"grid"``, ``"random"`` or ``"lhs"`` (Latin
            hypercube; :data:`kdiff.sweep.designs.DESIGNS`).
        samples: points of a random or LHS design (static axes are crossed
            with them as a grid).
        seed: key of random/LHS designs (``jax.random.key(seed)``).
        evaluator: ``"rollout"`` (:func:`kdiff.sim.rollout`), ``"online"``
            (:func:`kdiff.optim.online.online_rollout`) or ``"ga"`` (a GA per row).
        online: settings of the online rule.
        ga: settings of the GA.
        derive: derived-field hooks applied to every row
            (:data:`kdiff.sweep.paths.DERIVED`).
        chunk_size: rows per device per call; 0 picks one from the sweep alone
            (never from the device count, which keeps results identical on any
            number of devices): ``ceil(rows / 8)``, at most 2048 rollouts in
            flight per device.
        shortest_path: add ``shortest_mm`` (exact shortest collision-free path,
            :mod:`kdiff.analysis.lower_bound`) and ``excess_shortest`` columns.
    """

    config: Config
    scenarios: Scenario
    axes: tuple[Axis, ...]
    method: str = "grid"
    samples: int | None = None
    seed: int = 0
    evaluator: str = "rollout"
    online: OnlineSettings = OnlineSettings()
    ga: GASettings = GASettings()
    derive: tuple[str, ...] = ("avoid_universe",)
    chunk_size: int = 0
    shortest_path: bool = False

    def __post_init__(self):
        object.__setattr__(self, "axes", tuple(self.axes))
        object.__setattr__(self, "derive", tuple(self.derive))
        validate_spec(self)

    @property
    def num_scenarios(self) -> int:
        return int(self.scenarios.start.shape[0])

    def base_target(self, scenario_index: int = 0) -> SweepTarget:
        sc = jax.tree_util.tree_map(lambda x: x[scenario_index], self.scenarios)
        return SweepTarget(self.config, sc, self.online, self.ga)

    def static_axes(self) -> tuple[Axis, ...]:
        base = self.base_target()
        return tuple(a for a in self.axes if resolve(base, a.path).static)

    def traced_axes(self) -> tuple[Axis, ...]:
        base = self.base_target()
        return tuple(a for a in self.axes if not resolve(base, a.path).static)

    def describe(self) -> dict:
        """A JSON-ready description (used for provenance and the fingerprint)."""

        def tolist(x):
            return np.asarray(x).tolist()

        return {
            "config": config_mod.to_dict(self.config),
            "scenarios": {
                f.name: tolist(getattr(self.scenarios, f.name))
                for f in dataclasses.fields(Scenario)
            },
            "axes": [dataclasses.asdict(a) for a in self.axes],
            "method": self.method,
            "samples": self.samples,
            "seed": self.seed,
            "evaluator": self.evaluator,
            "online": dataclasses.asdict(self.online),
            "ga": self.ga.describe(),
            "derive": list(self.derive),
            "shortest_path": self.shortest_path,
            "dtype": str(jnp.asarray(self.scenarios.start).dtype),
        }

    def fingerprint(self) -> str:
        """Hash of everything that determines the table (not chunking/devices).

        Covers :meth:`describe`, every leaf and static field of the config and
        the scenarios, and the kdiff version; not the code itself, so delete
        an output directory after changing the simulator.
        """
        from kdiff._version import __version__

        digest = hashlib.sha256(__version__.encode())
        text = json.dumps(self.describe(), sort_keys=True, default=str)
        digest.update(text.encode())
        leaves, treedef = jax.tree_util.tree_flatten((self.config, self.scenarios))
        digest.update(str(treedef).encode())
        for leaf in leaves:
            a = np.asarray(leaf)
            digest.update(f"{a.dtype}{a.shape}".encode())
            digest.update(np.ascontiguousarray(a).tobytes())
        return digest.hexdigest()
