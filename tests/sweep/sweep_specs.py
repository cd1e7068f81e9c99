"""Sweep specifications shared by the sweep and fault tests: tasks and TOML text.

:data:`TASKS` are small tasks with one obstacle roughly in the way (the
sweep tests' scenarios); :func:`sweep_toml` writes a TOML specification on
the first of them, so that every test file spells only what its sweep
changes. tests/fault/fault_cases.py reads this file too.
"""

from __future__ import annotations

from collections.abc import Sequence

FRONT = "sensors.ranges_mm[1]"

TASKS = [
    ((0, 0), (300, 400), [(100, 100)]),
    ((0, 0), (400, 0), [(200, 10)]),
    ((50, 300), (350, 100), [(200, 200), (300, 300)]),
    ((0, 100), (300, 100), [(150, 90)]),
]


def _value(v) -> str:
    """A TOML value: strings quoted, sequences as arrays, numbers as Python
    writes them (``7`` stays an integer, ``2.0`` a float)."""
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(v)


def _table(header: str, fields: dict) -> str:
    return "\n".join([header, *(f"{k} = {_value(v)}" for k, v in fields.items())])


def sweep_toml(
    *,
    tasks: int,
    axes: Sequence[dict],
    max_steps: int,
    sensor: str | None = "long",
    **sections: dict,
) -> str:
    """A TOML sweep on the paper preset and the first ``tasks`` of :data:`TASKS`.

    Args:
        tasks: how many tasks (``[[scenarios.list]]``), 1 to 4.
        axes: one dict of ``[[axis]]`` keys each (``path``, ``values``...).
        max_steps: ``[base] max_steps``.
        sensor: ``[base] sensor``, or None for the preset's own.
        **sections: further tables by name (``sweep``, ``ga``, ``online``).
    """
    base = {"preset": "paper"} | ({} if sensor is None else {"sensor": sensor})
    parts = [_table("[base]", base | {"max_steps": max_steps})]
    for start, target, obstacles in TASKS[:tasks]:
        task = {"start": start, "target": target, "obstacles": obstacles}
        parts.append(_table("[[scenarios.list]]", task))
    parts += [_table(f"[{name}]", fields) for name, fields in sections.items()]
    parts += [_table("[[axis]]", axis) for axis in axes]
    return "\n\n".join(parts) + "\n"
