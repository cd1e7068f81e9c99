"""kdiff.xla_flags: the measured XLA:CPU flag is added only when safe."""

from __future__ import annotations

import os

from kdiff import xla_flags


def test_adds_the_flag_to_empty_flags():
    env = {}
    assert xla_flags.apply(env) == (xla_flags._jaxlib_version() >= (0, 10))
    if env:
        assert env["XLA_FLAGS"] == xla_flags.CPU_FLAG


def test_keeps_user_flags_and_appends():
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    xla_flags.apply(env)
    assert env["XLA_FLAGS"].startswith("--xla_force_host_platform_device_count=2")


def test_never_overrides_a_user_choice_of_the_same_flag():
    env = {"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=default"}
    assert not xla_flags.apply(env)
    assert env["XLA_FLAGS"] == "--xla_cpu_experimental_ynn_fusion_type=default"


def test_opt_out():
    env = {"KDIFF_KEEP_XLA_FLAGS": "1"}
    assert not xla_flags.apply(env)
    assert "XLA_FLAGS" not in env


def test_importing_kdiff_set_it_in_this_process():
    import kdiff  # noqa: F401

    if xla_flags._jaxlib_version() >= (0, 10):
        assert "xla_cpu_experimental_ynn_fusion_type" in os.environ["XLA_FLAGS"]
