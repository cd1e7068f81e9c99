"""Fixtures of the optimiser tests: a crash-and-resume check any optimiser runs."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import crash_after_saves

from kdiff.optim import run


@pytest.fixture
def assert_resumes_bit_identical(tmp_path, monkeypatch):
    """``check(opt, key, x0, num_steps, plain=None)``: a run killed just after
    its first checkpoint and resumed equals the uninterrupted run (``plain``,
    or a fresh one) leaf for leaf, history and state."""

    def check(opt, key, x0, num_steps, plain=None):
        plain = plain if plain is not None else run(opt, key, x0, num_steps)
        path = tmp_path / "run.ckpt"
        with crash_after_saves(monkeypatch):
            run(opt, key, x0, num_steps, checkpoint_path=path, checkpoint_every=2)
        resumed = run(opt, key, x0, num_steps, checkpoint_path=path, checkpoint_every=2)
        for a, b in zip(
            jax.tree.leaves((plain.history, plain.state)),
            jax.tree.leaves((resumed.history, resumed.state)),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    return check
