"""XLA:CPU compiler flags that kdiff's rollouts are measured to need.

XLA:CPU's experimental YNN fusion pass (on by default in recent jaxlib) fuses
the many tiny per-robot operations of a vmapped rollout (3 rays, 27 rules,
a few transcendental functions per step) into kernels that run slower than
XLA's own loop fusions. Disabling it with
``--xla_cpu_experimental_ynn_fusion_type=`` (an empty list of fusion types)
made the rollout benchmark 1.8x faster on the 2-core CPU (paper preset, batch
4096: 1.16e6 -> 2.07e6 robot-steps/s; value_and_grad / forward 4.45 -> 3.91);
numbers in results/bench_rollout.json.

:func:`apply` adds the flag to ``XLA_FLAGS`` when ``kdiff`` is imported, if
the user has not set that flag, the installed jaxlib is one it was measured
with (>= 0.10; an unknown flag would abort older XLA), and
``KDIFF_KEEP_XLA_FLAGS`` is not set. XLA reads ``XLA_FLAGS`` when its first
backend starts, so the flag only takes effect if kdiff is imported before the
first JAX computation; it only concerns the CPU backend.
"""

from __future__ import annotations

import importlib.metadata
import os

CPU_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
_MIN_JAXLIB = (0, 10)


def _jaxlib_version() -> tuple[int, ...]:
    try:
        text = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return ()
    parts = []
    for piece in text.split(".")[:2]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def apply(environ=os.environ) -> bool:
    """Add :data:`CPU_FLAG` to ``environ["XLA_FLAGS"]``; True if it was added."""
    if environ.get("KDIFF_KEEP_XLA_FLAGS"):
        return False
    current = environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in current:
        return False
    if _jaxlib_version() < _MIN_JAXLIB:
        return False
    environ["XLA_FLAGS"] = f"{current} {CPU_FLAG}".strip()
    return True
