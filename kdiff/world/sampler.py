"""Random navigation tasks: obstacles scattered near the straight path.

:func:`random_scenarios` (re-exported by :mod:`kdiff.world.scenario`) samples start,
target, heading and obstacles in JAX from one key and keeps, on the host, the
candidates whose start and target are clear of every obstacle, so that the
batch is concrete and deterministic in the key. Units: mm and rad.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from kdiff import validate
from kdiff.world.scenario import DEFAULT_SIDE_MM, Scenario


def random_scenarios(
    key: jax.Array,
    num: int,
    *,
    num_obstacles: tuple[int, int] = (1, 3),
    arena_mm: float = 600.0,
    min_distance_mm: float = 200.0,
    lateral_std_mm: float = 25.0,
    side_mm: float = DEFAULT_SIDE_MM,
    robot_radius_mm: float = 0.0,
    margin_mm: float = 10.0,
) -> Scenario:
    """Random navigation tasks with obstacles placed near the straight path.

    Start and target are uniform in ``[0, arena_mm]^2`` at least
    ``min_distance_mm`` apart; the start heading is uniform in ``[-pi, pi)``.
    Each scenario gets between ``num_obstacles[0]`` and ``num_obstacles[1]``
    squares, centred at a uniform fraction in [0.2, 0.8] of the way from start
    to target plus a Gaussian lateral offset; unused slots are padding.
    Candidates whose start or target lies within ``robot_radius_mm +
    margin_mm`` of an obstacle are rejected (sampled in JAX, filtered on the
    host, so the result is concrete and deterministic in ``key``).

    Returns:
        A batched :class:`Scenario` with leading axis ``num``.

    Raises:
        ValueError: naming the argument, for a non-number, a count outside
            ``[1, MAX_SLOTS]`` obstacles (:data:`kdiff.validate.MAX_SLOTS`),
            ``arena_mm`` not in ``(0, L]``, a negative distance or a side
            below the coordinate resolution (:mod:`kdiff.validate`).
    """
    num = validate.integer("num", num, 1)
    if not isinstance(num_obstacles, Sequence | np.ndarray) or len(num_obstacles) != 2:
        raise ValueError(
            f"num_obstacles must be (lo, hi) integers, got {num_obstacles!r}"
        )
    lo, hi = (
        validate.integer(f"num_obstacles[{i}]", n, 1, validate.MAX_SLOTS)
        for i, n in enumerate(num_obstacles)
    )
    if not (1 <= lo <= hi):
        raise ValueError(
            f"num_obstacles must satisfy 1 <= lo <= hi, got {num_obstacles}"
        )
    limit = validate.COORD_LIMIT_MM
    arena_mm = validate.number("arena_mm", arena_mm, 0, limit, low_open=True, unit="mm")
    for name, value in (
        ("min_distance_mm", min_distance_mm),
        ("lateral_std_mm", lateral_std_mm),
        ("robot_radius_mm", robot_radius_mm),
        ("margin_mm", margin_mm),
    ):
        validate.number(name, value, 0, 2 * limit, unit="mm")
    side_mm = validate.number(
        "side_mm", side_mm, validate.COORD_RESOLUTION_MM, 2 * limit, unit="mm"
    )
    out: list[np.ndarray] = []
    found = 0
    attempt = 0
    while found < num:
        k = jax.random.fold_in(key, attempt)
        attempt += 1
        if attempt > 50:
            raise RuntimeError(
                "random_scenarios: too many rejections; relax the limits"
            )
        m = 2 * (num - found) + 16
        rows = _accepted_candidates(
            k,
            m,
            num_obstacles,
            arena_mm,
            min_distance_mm,
            lateral_std_mm,
            side_mm,
            robot_radius_mm + margin_mm,
        )[: num - found]
        found += len(rows)
        out.append(rows)
    flat = np.concatenate(out)
    return Scenario(
        start=jnp.asarray(flat[:, 0:3]),
        target=jnp.asarray(flat[:, 3:5]),
        centers=jnp.asarray(flat[:, 5 : 5 + 2 * hi].reshape(num, hi, 2)),
        sides=jnp.asarray(flat[:, 5 + 2 * hi :]),
    )


def _accepted_candidates(
    key, m, num_obstacles, arena_mm, min_distance_mm, lateral_std_mm, side_mm, need
) -> np.ndarray:
    """``m`` candidates of :func:`random_scenarios` from ``key``, those kept:
    rows ``(start x, y, heading, target x, y, centres (hi, 2) flat, sides (hi,))``
    whose start and target are farther than ``need`` mm from every obstacle.
    """
    lo, hi = num_obstacles
    ks = jax.random.split(key, 6)
    start = jax.random.uniform(ks[0], (m, 2), maxval=arena_mm)
    target = jax.random.uniform(ks[1], (m, 2), maxval=arena_mm)
    heading = jax.random.uniform(ks[2], (m,), minval=-jnp.pi, maxval=jnp.pi)
    frac = jax.random.uniform(ks[3], (m, hi), minval=0.2, maxval=0.8)
    lateral = lateral_std_mm * jax.random.normal(ks[4], (m, hi))
    count = jax.random.randint(ks[5], (m,), lo, hi + 1)
    start, target, heading, frac, lateral, count = (
        np.asarray(a) for a in (start, target, heading, frac, lateral, count)
    )
    seg = target - start
    length = np.linalg.norm(seg, axis=-1)
    normal = np.stack([-seg[:, 1], seg[:, 0]], -1) / np.maximum(length, 1e-9)[:, None]
    centers = (
        start[:, None]
        + frac[..., None] * seg[:, None]
        + lateral[..., None] * normal[:, None]
    )
    sides = np.where(np.arange(hi)[None] < count[:, None], side_mm, 0.0)
    ok = length >= min_distance_mm
    for p in (start, target):
        q = np.abs(p[:, None] - centers) - 0.5 * side_mm
        gap = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
        ok &= np.all((gap > need) | (sides <= 0), axis=-1)
    idx = np.flatnonzero(ok)
    return np.concatenate(
        [
            start[idx],
            heading[idx, None],
            target[idx],
            centers[idx].reshape(len(idx), -1),
            sides[idx],
        ],
        axis=-1,
    )
