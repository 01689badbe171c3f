"""One thread for the BLAS under JAX's CPU linear algebra, set when parasim_jax is imported.

On a CPU, jaxlib's LAPACK kernels (``jnp.linalg.qr``, ``solve``, ``cholesky`` ..., and so the
QR step of optimistix's Levenberg-Marquardt that the diagnosis, the study's polish and the
campaign fits use) call the LAPACK and BLAS that SciPy ships (``scipy.linalg.cython_lapack``;
in a wheel install its own OpenBLAS, ``scipy.libs/libscipy_openblas*``). OpenBLAS runs one
worker thread per core and, after each call, keeps its workers spinning for a while in case
another call comes. The fits' matrices are small (a few hundred residuals by about twenty
parameters), so the workers bring nothing, and their spinning takes the cores that XLA's own
threads compute on: a profile of the warm wind_shear diagnosis on the project's 2-core
machine (2026-12-25) had 38 % of the process's CPU samples in OpenBLAS's idle loop
(``blas_thread_server``), and the same diagnosis ran in 26.2 s with one BLAS thread against
37.3 s with two (``benchmarks/results/blas_threads.md`` for the alternated measurement).

:func:`configure` therefore sets that BLAS to one thread (threadpoolctl, the maintained
library for this; OpenBLAS reads ``OPENBLAS_NUM_THREADS`` only when it is loaded, which may
have happened before parasim_jax was imported). The results are the same: a one-thread QR of
these sizes does the same arithmetic. NumPy's own BLAS (``numpy.libs``, a separate library in a
wheel install) is left alone, so a user's large NumPy products keep their threads; SciPy's
own ``scipy.linalg`` calls do run on one thread afterwards. Where SciPy's BLAS cannot be told
from NumPy's (a system or conda OpenBLAS that both load), the one library is limited.

``PARASIM_JAX_BLAS_THREADS`` (before importing): unset or ``1``, one thread; ``N`` for N
threads; ``0`` leaves the BLAS as it is.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "PARASIM_JAX_BLAS_THREADS"
_state: dict = {"threads": None, "libraries": [], "why": "not configured yet"}


def threads_from_env(environ=None) -> int | None:
    """The thread count ``PARASIM_JAX_BLAS_THREADS`` asks for (default 1), or None (``0``:
    leave the BLAS alone).

    Raises:
        ValueError: a value that is not a whole number >= 0 (the variable's name and value
            in the message).
    """
    environ = os.environ if environ is None else environ
    raw = environ.get(ENV, "1").strip() or "1"
    try:
        n = int(raw)
    except ValueError:
        n = -1
    if n < 0:
        raise ValueError(f"{ENV}={raw!r}: give a whole number of threads >= 1, or 0 to leave the BLAS alone")
    return None if n == 0 else n


def _scipy_blas(controllers) -> list:
    """The library controllers of the BLAS that SciPy (and so jaxlib's LAPACK kernels) uses:
    those inside SciPy's installation, or all of them where none is (a shared system BLAS)."""
    import scipy

    root = Path(scipy.__file__).resolve().parent
    mine = [c for c in controllers
            if c.filepath and (Path(c.filepath).resolve().parent.name == "scipy.libs"
                               or root in Path(c.filepath).resolve().parents)]
    return mine or list(controllers)


def configure(environ=None) -> dict:
    """Set the BLAS under JAX's CPU LAPACK kernels to ``PARASIM_JAX_BLAS_THREADS`` threads
    (default 1). Returns :func:`status`. Never raises for a missing optional piece: without
    threadpoolctl or SciPy nothing is changed and ``status()["why"]`` says so."""
    n = threads_from_env(environ)
    if n is None:
        _state.update(threads=None, libraries=[], why=f"{ENV}=0: left as it is")
        return status()
    try:
        import scipy.linalg.cython_lapack  # noqa: F401 - loads the BLAS that jaxlib's LAPACK kernels call
        from threadpoolctl import ThreadpoolController
    except ImportError as e:  # pragma: no cover - both are installed with parasim_jax
        _state.update(threads=None, libraries=[], why=f"not set: {e}")
        return status()
    libs = _scipy_blas(ThreadpoolController().select(user_api="blas").lib_controllers)
    for lib in libs:
        lib.set_num_threads(n)
    _state.update(threads=n, libraries=[lib.filepath for lib in libs],
                  why=f"{len(libs)} BLAS librar{'y' if len(libs) == 1 else 'ies'} set to {n} thread(s)")
    return status()


def status() -> dict:
    """What :func:`configure` did: ``threads`` (None if nothing was set), ``libraries`` (the
    files limited) and ``why``."""
    return dict(_state)
