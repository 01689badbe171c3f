"""The XLA settings parasim_jax asks for at import (``parasim_jax._xla_flags``)."""

import os
import subprocess
import sys

from parasim_jax import _xla_flags

FAST = "--xla_cpu_use_fusion_emitters=false"


def test_defaults_add_devices_and_classic_emitters():
    assert _xla_flags("", {}, 2, "0.10.2").split() == ["--xla_force_host_platform_device_count=2", FAST]


def test_single_core_gets_no_device_flag():
    assert _xla_flags("", {}, 1, "0.10.2") == FAST


def test_user_flags_are_kept_and_not_overridden():
    user = "--xla_force_host_platform_device_count=8 --xla_cpu_use_fusion_emitters=true"
    assert _xla_flags(user, {}, 2, "0.10.2") == user
    assert _xla_flags("--foo=1", {}, 2, "0.10.2").split() == ["--foo=1", "--xla_force_host_platform_device_count=2", FAST]


def test_opt_outs():
    env = {"PARASIM_JAX_CPU_DEVICES": "1", "PARASIM_JAX_CPU_FAST_COMPILE": "0"}
    assert _xla_flags("", env, 2, "0.10.2") == ""
    assert _xla_flags("", {"PARASIM_JAX_CPU_DEVICES": "4"}, 2, "0.10.2").split()[0] == "--xla_force_host_platform_device_count=4"


def test_untested_jaxlib_gets_no_emitter_flag():
    # an XLA that does not know the flag aborts at backend start, so it is only passed to tested releases
    assert FAST not in _xla_flags("", {}, 2, "0.11.0")
    assert FAST not in _xla_flags("", {}, 2, "")


def test_installed_jax_accepts_the_flags():
    """A fresh interpreter imports parasim_jax, starts the CPU backend with its flags and computes."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PARASIM_JAX_CPU_FAST_COMPILE")}
    code = ("import os, parasim_jax, jax, jax.numpy as jnp; "
            "print(os.environ['XLA_FLAGS']); print(float(jax.jit(lambda x: jnp.sin(x) * 2)(1.0)))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    flags, value = out.stdout.split("\n")[:2]
    assert FAST in flags.split()
    assert abs(float(value) - 1.682941969615793) < 1e-12
