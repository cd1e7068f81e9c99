"""Throughput measurements of batched rollouts (used by experiments/).

Benchmarks print and write numbers; tests never assert on them. A rollout
always runs its full static step budget (finished robots are frozen by the
done mask but still computed), so robot-steps per second is
``batch * max_steps / wall time``, the compute actually done.

Every timing is a :class:`Timing`: several repeats after a warm-up, with the
min/median/max, the load average before and after, and the CPU that *other*
processes used while it ran (:func:`cpu_seconds`: the machine's busy CPU time
minus this process's, so the benchmark's own core does not count), so a number
taken on a busy machine says so (:func:`machine_busy`). Two things compared
by their ratio are timed in alternating rounds (:func:`alternating`, the
rounds merged by :func:`pooled`, their ratio taken round by round by
:func:`round_ratio`). :func:`exp_rate` and
:func:`transcendentals_per_step` give the machine limit the benchmark quotes
beside its result.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.extend
import jax.numpy as jnp

from kdiff import sim
from kdiff.config import Config
from kdiff.model.controllers import Conclusions
from kdiff.sim import kernel as batched
from kdiff.world.scenario import Scenario

# Other processes using more than BUSY_OTHERS_PER_CORE of the cores count as
# busy; where the platform cannot say, a one-minute load average (which
# includes the benchmark itself) above BUSY_LOAD_PER_CORE of them does.
BUSY_OTHERS_PER_CORE = 0.25
BUSY_LOAD_PER_CORE = 0.5
_TRANSCENDENTAL = ("exp", "atan2", "sin", "cos", "sqrt", "logistic", "tan", "log")


class Timing(NamedTuple):
    """Wall times of repeated calls, seconds, and the machine's load."""

    seconds: tuple[float, ...]
    load_before: float  # one-minute load average
    load_after: float
    # Cores' worth of CPU other processes used during the repeats (steal time
    # included); None where /proc/stat is unavailable.
    others_cores: float | None = None

    @property
    def min(self) -> float:
        return min(self.seconds)

    @property
    def median(self) -> float:
        return statistics.median(self.seconds)

    @property
    def max(self) -> float:
        return max(self.seconds)

    @property
    def busy(self) -> bool:
        if self.others_cores is not None:
            return machine_busy(self.others_cores, share=BUSY_OTHERS_PER_CORE)
        return machine_busy(max(self.load_before, self.load_after))

    def summary(self, work: float = 1.0) -> dict:
        """JSON-ready: ``work / seconds`` at min/median/max time, and the load."""
        return {
            "seconds_min": self.min,
            "seconds_median": self.median,
            "seconds_max": self.max,
            "rate_best": work / self.min,
            "rate_median": work / self.median,
            "rate_worst": work / self.max,
            "repeats": len(self.seconds),
            "load_before": self.load_before,
            "load_after": self.load_after,
            "others_cores": self.others_cores,
            "busy": self.busy,
        }


def load_average() -> float:
    """One-minute load average (0.0 where the platform has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return 0.0


def cpu_seconds() -> tuple[float, float] | None:
    """(busy CPU seconds of the whole machine, of this process) since boot/start.

    Machine time is /proc/stat's user, nice, system, irq, softirq and steal
    (time a hypervisor gave other guests); None where there is no /proc/stat.
    """
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    ticks = [int(v) for v in fields[1:]]
    busy = sum(ticks[:3]) + sum(ticks[5:8])  # user nice system . . irq softirq steal
    times = os.times()
    return busy / os.sysconf("SC_CLK_TCK"), times.user + times.system


def others_cores(start, end, wall_s: float) -> float | None:
    """Cores' worth of CPU used by other processes between two cpu_seconds()."""
    if start is None or end is None or wall_s <= 0:
        return None
    machine, own = end[0] - start[0], end[1] - start[1]
    return max(machine - own, 0.0) / wall_s


def machine_busy(
    load: float, cores: int | None = None, share: float = BUSY_LOAD_PER_CORE
) -> bool:
    """True when ``load`` (cores in use) exceeds ``share`` of the cores."""
    return load > share * (cores or os.cpu_count() or 1)


def time_repeats(fn: Callable, *args, repeats: int = 5) -> Timing:
    """Wall times of ``fn(*args)`` over ``repeats`` calls after a warm-up."""
    jax.block_until_ready(fn(*args))
    before, cpu0, wall0 = load_average(), cpu_seconds(), time.perf_counter()
    seconds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        seconds.append(time.perf_counter() - t0)
    others = others_cores(cpu0, cpu_seconds(), time.perf_counter() - wall0)
    return Timing(tuple(seconds), before, load_average(), others)


def pooled(timings) -> Timing:
    """Several rounds' timings as one: every call's seconds, the worst load
    (and the most CPU other processes used in any round)."""
    others = [t.others_cores for t in timings if t.others_cores is not None]
    return Timing(
        tuple(x for t in timings for x in t.seconds),
        max(t.load_before for t in timings),
        max(t.load_after for t in timings),
        max(others) if others else None,
    )


def alternating(
    calls: dict[str, Callable[[], object]], rounds: int, repeats: int = 3
) -> dict[str, list[Timing]]:
    """Every zero-argument call of ``calls`` timed in ``rounds`` rounds.

    Each round times each call in turn (``repeats`` calls after a warm-up,
    :func:`time_repeats`), so the calls of one round ran seconds apart and
    under the same machine state: compare them by their ratio in
    each round, not by timings taken at different times (on this shared
    machine one benchmark's rate moved by 1.76x between the start and the
    end of a run). Returns each call's per-round :class:`Timing` list.
    """
    if not (isinstance(rounds, int) and rounds >= 1):
        raise ValueError(f"rounds must be an int >= 1, got {rounds!r}")
    out = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            out[name].append(time_repeats(call, repeats=repeats))
    return out


class RoundRatio(NamedTuple):
    """A ratio of two calls timed in the same rounds (:func:`round_ratio`)."""

    median: float
    min: float
    max: float


def round_ratio(numerator, denominator, scale: float = 1.0) -> RoundRatio:
    """``scale`` x (numerator's best time / denominator's best time), round by
    round, of two per-round :class:`Timing` lists of :func:`alternating`: the
    median over rounds, with the rounds' min and max. A ratio of rates is one
    of times inverted (``round_ratio(other, mine, my_work / other_work)``)."""
    ratios = sorted(
        scale * n.min / d.min for n, d in zip(numerator, denominator, strict=True)
    )
    return RoundRatio(statistics.median(ratios), ratios[0], ratios[-1])


def time_call(fn: Callable, *args, repeats: int = 3) -> float:
    """Best wall time in seconds of ``fn(*args)`` over ``repeats`` after a warm-up."""
    return time_repeats(fn, *args, repeats=repeats).min


def batched_metrics(
    config: Config, fast: bool | None = None, approx_math: bool = False
) -> Callable[[Scenario], sim.Metrics]:
    """Batch of scenarios -> batch of metrics, through :func:`sim.metrics_batch`."""
    return lambda sc: sim.metrics_batch(config, sc, fast=fast, approx_math=approx_math)


def episode_loss(
    avoid_conclusions: jax.Array,
    config: Config,
    scenarios: Scenario,
    fast: bool | None = None,
    approx_math: bool = False,
):
    """Mean over a batch of path length plus final distance to the target (mm)."""
    m = sim.metrics_batch(
        config,
        scenarios,
        Conclusions(avoid=avoid_conclusions[None]),
        fast=fast,
        approx_math=approx_math,
    )
    return jnp.mean(m.path_length_mm + m.final_distance_mm)


def gradient_cost_ratio(
    config: Config,
    scenario: Scenario,
    gradient_gate: str | None = None,
    rounds: int = 3,
    repeats: int = 3,
    batch: int = 1,
) -> RoundRatio:
    """Value-and-gradient time over forward time of one optimiser rollout.

    The rollout the gradient methods of Table 2 differentiate: the episode
    cost of the conclusions (:func:`kdiff.optim.objective.conclusion_cost`,
    the reference path for one scenario) through ``gradient_gate``
    (:func:`kdiff.config.with_gradient_gate`), forward against
    ``jax.value_and_grad`` of the same function, timed in alternating rounds
    (:func:`alternating`, best of ``repeats`` calls each) and compared round
    by round (:func:`round_ratio`). ``1 + r`` of the robot-step equivalents
    (:func:`kdiff.studies.protocol.equivalents`) is this ratio.

    ``batch > 1``: the rollouts of ``batch`` runs batched together
    (:func:`kdiff.optim.run_batch` vmaps each run's one-robot gradient), the
    sum of ``batch`` such costs ``jax.vmap``-ed over copies of the defaults.
    """
    from kdiff.config import with_gradient_gate
    from kdiff.optim.driver import check_count
    from kdiff.optim.objective import conclusion_cost

    batch = check_count("batch", batch)
    surrogate = with_gradient_gate(config, gradient_gate)
    x = Conclusions.of(config.controller)

    def cost(c):
        return conclusion_cost(c, surrogate, scenario)

    if batch == 1:
        return value_and_grad_ratio(cost, x, rounds, repeats)
    xs = jax.tree_util.tree_map(lambda a: jnp.stack([a] * batch), x)
    return value_and_grad_ratio(
        lambda c: jnp.sum(jax.vmap(cost)(c)), xs, rounds, repeats
    )


def value_and_grad_ratio(cost, x, rounds: int = 3, repeats: int = 3) -> RoundRatio:
    """``jax.value_and_grad(cost)(x)``'s time over ``cost(x)``'s, both jitted,
    timed in alternating rounds (:func:`alternating`, best of ``repeats``
    calls each) and compared round by round (:func:`round_ratio`)."""
    forward = jax.jit(cost)
    value_and_grad = jax.jit(jax.value_and_grad(cost))
    timed = alternating(
        {"forward": lambda: forward(x), "value_and_grad": lambda: value_and_grad(x)},
        rounds=rounds,
        repeats=repeats,
    )
    return round_ratio(timed["value_and_grad"], timed["forward"])


def population_gradient_ratio(
    config: Config,
    scenarios: Scenario,
    population: int,
    gradient_gate: str | None = None,
    rounds: int = 3,
    repeats: int = 3,
) -> RoundRatio:
    """Value-and-gradient time over forward time of one population's mean cost.

    The rollouts a first-order distribution fit differentiates
    (:func:`kdiff.optim.distribution_adam.distribution_adam`): ``population``
    conclusion sets (the defaults, perturbed by a fixed key) each on every
    scenario of the batch, :func:`kdiff.optim.objective.population_cost`
    through ``gradient_gate``, forward against ``jax.value_and_grad`` of its
    sum, in alternating rounds (:func:`alternating`) compared round by round
    (:func:`round_ratio`). The cost records no rows (the kernel accumulates
    its collision term), so the kernel's reverse pass is
    :data:`kdiff.sim.kernel.BACKWARD`'s (the adjoint by default).
    """
    from kdiff.config import with_gradient_gate
    from kdiff.optim.objective import population_cost

    surrogate = with_gradient_gate(config, gradient_gate)
    x = Conclusions.of(config.controller)
    key = jax.random.key(0)
    pop = jax.tree_util.tree_map(
        lambda a: a[None] + jax.random.normal(key, (population,) + a.shape, a.dtype),
        x,
    )

    def total(p):
        return jnp.sum(population_cost(p, surrogate, scenarios))

    return value_and_grad_ratio(total, pop, rounds, repeats)


def exp_rate(num: int = 1 << 22, repeats: int = 5) -> float:
    """Measured float32 ``exp`` throughput of the default device, per second."""
    x = jnp.linspace(-4.0, 4.0, num, dtype=jnp.float32)
    fn = jax.jit(jnp.exp)
    return num / time_repeats(fn, x, repeats=repeats).min


def _count(jaxpr, names) -> int:
    total = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in names:
            total += 1
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            total += _count(sub, names)
    return total


def transcendentals_per_step(config: Config, scenarios: Scenario) -> int:
    """Transcendental calls (exp, atan2, sin, cos, sqrt, sigmoid) per robot-step.

    Counted in the fast kernel's scan body as written (one robot, one step),
    before XLA duplicates any into several fused loops.
    """
    one = jax.tree_util.tree_map(lambda a: a[:1], scenarios)
    jaxpr = jax.make_jaxpr(lambda sc: batched.rollout(config, sc))(one).jaxpr
    (scan,) = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
    return _count(scan.params["jaxpr"].jaxpr, _TRANSCENDENTAL)


def fusions_per_step(fn: Callable, *args) -> int:
    """Fused loops XLA runs per scan step of ``fn(*args)``.

    The fusion instructions of the compiled program's while-loop body (the
    largest one, if there are several); each is one sweep over the batch.
    """
    text = jax.jit(fn).lower(*args).compile().as_text()
    bodies = [
        block
        for block in text.split("\n\n")
        if "/while/body" in block and "ROOT %tuple" in block
    ]
    return max((block.count(" fusion(") for block in bodies), default=0)
