"""The XLA settings parasim_jax asks for at import (``parasim_jax._xla_flags``)."""

import os
import subprocess
import sys

import numpy as np

from parasim_jax import _xla_flags

FAST = "--xla_cpu_use_fusion_emitters=false"
LOOPS = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


def test_defaults_add_devices_and_classic_emitters():
    assert _xla_flags("", {}, 2, "0.10.2").split() == ["--xla_force_host_platform_device_count=2", FAST, LOOPS]


def test_single_core_gets_no_device_flag():
    assert _xla_flags("", {}, 1, "0.10.2").split() == [FAST, LOOPS]


def test_user_flags_are_kept_and_not_overridden():
    user = ("--xla_force_host_platform_device_count=8 --xla_cpu_use_fusion_emitters=true "
            "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0")
    assert _xla_flags(user, {}, 2, "0.10.2") == user
    assert _xla_flags("--foo=1", {}, 2, "0.10.2").split() == [
        "--foo=1", "--xla_force_host_platform_device_count=2", FAST, LOOPS]


def test_user_backend_options_get_the_loop_key_added():
    out = _xla_flags("--xla_backend_extra_options=a=1,b", {}, 1, "0.10.2").split()
    assert out == ["--xla_backend_extra_options=a=1,b,xla_cpu_small_while_loop_byte_threshold=1000000000", FAST]


def test_opt_outs():
    env = {"PARASIM_JAX_CPU_DEVICES": "1", "PARASIM_JAX_CPU_FAST_COMPILE": "0", "PARASIM_JAX_CPU_FUSED_LOOPS": "0"}
    assert _xla_flags("", env, 2, "0.10.2") == ""
    assert _xla_flags("", {"PARASIM_JAX_CPU_FUSED_LOOPS": "0"}, 1, "0.10.2") == FAST
    assert _xla_flags("", {"PARASIM_JAX_CPU_DEVICES": "4"}, 2, "0.10.2").split()[0] == "--xla_force_host_platform_device_count=4"


def test_untested_jaxlib_gets_no_emitter_flag():
    # an XLA that does not know the flag aborts at backend start, so it is only passed to tested releases
    for version in ("0.11.0", ""):
        assert FAST not in _xla_flags("", {}, 2, version)
        assert "xla_backend_extra_options" not in _xla_flags("", {}, 2, version)


def test_installed_jax_accepts_the_flags():
    """A fresh interpreter imports parasim_jax, starts the CPU backend with its flags and computes."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PARASIM_JAX_CPU_FAST_COMPILE")}
    code = ("import os, parasim_jax, jax, jax.numpy as jnp; "
            "print(os.environ['XLA_FLAGS']); print(float(jax.jit(lambda x: jnp.sin(x) * 2)(1.0)))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    flags, value = out.stdout.split("\n")[:2]
    assert FAST in flags.split() and LOOPS in flags.split()
    assert abs(float(value) - 1.682941969615793) < 1e-12


# states and their sensitivities of a short descent: run in this process (which has
# parasim_jax's flags) and in a fresh one with the loop flag off
_VALUES = """
import diffrax, numpy as np, jax, jax.numpy as jnp, parasim_jax as ps
def values():
    y0 = jnp.array([0.0, 0.0, 8.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, -1000.0])
    ts = jnp.linspace(0.0, 20.0, 41)
    f = lambda th: ps.simulate(ps.G12(), y0, ts, params=ps.ModelParams.from_array(th),
                               adjoint=diffrax.ForwardMode()).states[:, [0, 2, 5, 11]]
    th = ps.ModelParams().to_array()
    return np.concatenate([jax.jit(f)(th).ravel(), jax.jit(jax.jacfwd(f))(th).ravel()])
"""
_SIM = _VALUES + "import sys\nnp.save(sys.argv[1], values())\n"


def test_fused_loops_agree_with_kernel_by_kernel_execution(tmp_path):
    """The loop flag changes how XLA runs the solver's loop, not what it computes."""
    out = {}
    from parasim_jax._parallel import fused_loops

    if fused_loops():  # this process has the setting on: its own run is the fused one
        ns = {}
        exec(_VALUES, ns)
        out["1"] = ns["values"]()
    for setting in [s for s in ("1", "0") if s not in out]:
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env["PARASIM_JAX_CPU_FUSED_LOOPS"] = setting
        path = tmp_path / f"loops{setting}.npy"
        run = subprocess.run([sys.executable, "-c", _SIM, str(path)], env=env, capture_output=True, text=True,
                             timeout=180)
        assert run.returncode == 0, run.stderr[-2000:]
        out[setting] = np.load(path)
    fused, plain = out["1"], out["0"]
    assert np.all(np.isfinite(fused)) and fused.shape == plain.shape
    np.testing.assert_allclose(fused, plain, rtol=1e-10, atol=1e-10 * np.abs(plain).max())
