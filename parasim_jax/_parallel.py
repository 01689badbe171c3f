"""Batches across all local devices: ``batch_vmap`` = ``vmap`` sharded over devices
(``batch_shard`` for a function that maps over its batch itself).

XLA's CPU backend runs one small-op program on one core. parasim_jax therefore asks XLA, at
import and only if the CPU backend has not started yet, for one host "device" per core
(``--xla_force_host_platform_device_count``; opt out with ``PARASIM_JAX_CPU_DEVICES=1``, or
set the count). :func:`batch_vmap` splits a batch over those devices with ``shard_map``, so
each core integrates its share with its own adaptive step count. On a single GPU it is plain
``vmap``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec


def _batch_size(args) -> int:
    sizes = {int(np.shape(leaf)[0]) for leaf in jax.tree_util.tree_leaves(args)}
    if len(sizes) != 1:
        raise ValueError(f"batch_vmap / batch_shard: every argument leaf needs the same leading batch size, "
                         f"got {sorted(sizes)}")
    return sizes.pop()


def batch_vmap(fn, devices=None):
    """Like ``jax.vmap(fn)`` over the leading axis of every argument, split across devices.

    The batch is padded (repeating its last member) to a multiple of the device count and
    the padding is dropped from the result, so any batch size works. Results are identical
    to ``jax.vmap(fn)``. Wrap the returned function in ``jax.jit`` / ``eqx.filter_jit``.

    Args:
        fn: a function of array pytrees (all arguments batched along axis 0).
        devices: devices to use (default ``jax.local_devices()``).
    """
    return functools.wraps(fn)(batch_shard(jax.vmap(fn), devices))


def batch_shard(fn, devices=None):
    """Split a batch over devices for a function ``fn`` that itself maps over the batch.

    ``fn`` takes and returns pytrees whose leaves share a leading batch axis, and treats
    the members independently (as ``jax.vmap(g)`` does, or a loop written over a batched
    state); each device gets a contiguous share of the batch (padded as in
    :func:`batch_vmap`) and runs ``fn`` on it.
    """

    @functools.wraps(fn)
    def wrapped(*args):
        devs = list(devices) if devices is not None else jax.local_devices()
        n_dev = len(devs)
        if n_dev == 1:
            return fn(*args)
        n = _batch_size(args)
        pad = (-n) % n_dev
        if pad:
            args = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), args)
        mesh = Mesh(np.array(devs), ("batch",))
        spec = PartitionSpec("batch")
        out = jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(*args)
        if pad:
            out = jax.tree_util.tree_map(lambda a: a[:n], out)
        return out

    return wrapped
