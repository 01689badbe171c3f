"""The BLAS under JAX's CPU LAPACK kernels is set to one thread at import (``parasim_jax._blas``)."""

import os
import subprocess
import sys

import pytest
from threadpoolctl import threadpool_info

from parasim_jax import _blas


def test_the_environment_variable_is_read_and_checked():
    assert _blas.threads_from_env({}) == 1
    assert _blas.threads_from_env({_blas.ENV: ""}) == 1
    assert _blas.threads_from_env({_blas.ENV: "3"}) == 3
    assert _blas.threads_from_env({_blas.ENV: "0"}) is None
    for bad in ("-1", "two", "1.5"):
        with pytest.raises(ValueError, match=rf"{_blas.ENV}='{bad}'"):
            _blas.threads_from_env({_blas.ENV: bad})


def test_import_limits_scipys_blas_and_leaves_numpys_alone():
    st = _blas.status()
    if os.environ.get(_blas.ENV, "1") == "0":
        pytest.skip("the BLAS setting is switched off in this environment")
    assert st["threads"] == 1 and st["libraries"], st
    info = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    for path in st["libraries"]:
        assert info[path] == 1
    others = [p for p in info if p not in st["libraries"]]
    if others and (os.cpu_count() or 1) > 1:  # NumPy's own OpenBLAS (a wheel install) keeps its threads
        assert all(info[p] > 1 for p in others if "numpy" in p), info


def _blas_threads_in_a_fresh_process(setup: str, env: dict) -> dict:
    code = (f"{setup}; from threadpoolctl import threadpool_info; "
            "print(repr({i['filepath']: i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return eval(out.stdout.strip().splitlines()[-1])  # noqa: S307 - our own repr of a dict


def test_the_opt_out_leaves_the_blas_as_it_is():
    """With ``PARASIM_JAX_BLAS_THREADS=0`` the thread counts are those of a process that never
    imported parasim_jax."""
    env = dict(os.environ, **{_blas.ENV: "0"})
    untouched = _blas_threads_in_a_fresh_process("import numpy, scipy.linalg.cython_lapack", env)
    opted_out = _blas_threads_in_a_fresh_process("import parasim_jax, scipy.linalg.cython_lapack", env)
    limited = _blas_threads_in_a_fresh_process("import parasim_jax, scipy.linalg.cython_lapack", dict(os.environ, **{_blas.ENV: "1"}))
    common = sorted(set(untouched) & set(opted_out))
    assert common, (untouched, opted_out)  # SciPy's BLAS is loaded in both
    assert {p: opted_out[p] for p in common} == {p: untouched[p] for p in common}
    assert any(limited[p] == 1 for p in common)
