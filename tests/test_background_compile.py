"""``parasim_jax._parallel``'s background compiles: the placeholders they compile on, and a
process that ends while one is still running."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import parasim_jax  # noqa: F401  (float64, host devices)
from parasim_jax._parallel import batch_like, batch_shard

REPO = Path(__file__).resolve().parents[1]


def test_batch_like_has_the_placement_batch_shard_gives():
    n = 2 * len(jax.local_devices())
    f = jax.jit(batch_shard(lambda a, b: (a * 2.0, b + 1)))
    out = f(jnp.ones((n, 3)), jnp.arange(n))
    like = batch_like(jax.eval_shape(f, jnp.ones((n, 3)), jnp.arange(n)))
    for real, placeholder in zip(out, like):
        assert real.shape == placeholder.shape and real.dtype == placeholder.dtype
        assert real.sharding == placeholder.sharding
        assert not np.any(np.asarray(placeholder))
    if len(jax.local_devices()) > 1:  # a padded batch comes back sliced: no placement known in advance
        assert batch_like(jax.eval_shape(f, jnp.ones((n + 1, 3)), jnp.arange(n + 1))) is None


def test_a_process_that_exits_during_a_background_compile_keeps_its_exit_code():
    """XLA aborts the process (134) if the interpreter shuts down under a running compile;
    the compile thread is therefore joined at exit and the caller's exit code survives."""
    script = textwrap.dedent("""
        import sys
        import jax, jax.numpy as jnp
        import parasim_jax
        from parasim_jax._parallel import compile_in_background

        def f(x):
            return jax.lax.fori_loop(0, 10, lambda i, c: sum(jnp.sin(c * (i + j)) ** 2 for j in range(300)), x)

        t = compile_in_background(lambda: jax.jit(f).lower(jnp.ones(7)).compile())
        print("alive", t.is_alive(), flush=True)
        sys.exit(130)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO,
                          env={**os.environ, "PARASIM_JAX_CACHE": "0"}, timeout=300)
    assert "alive True" in proc.stdout, (proc.stdout, proc.stderr[-2000:])
    assert proc.returncode == 130, proc.stderr[-2000:]
