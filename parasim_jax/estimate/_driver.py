"""One host-side loop for the estimators' compiled chunks of iterations.

SPSA (:func:`~parasim_jax.estimate.multistart`, :func:`~parasim_jax.estimate.minimize`, the
study) and the gradient estimators (:func:`~parasim_jax.estimate.fit_multistart`) run a batch
of starts the same way: a compiled ``init``, then a compiled ``chunk(state, n)`` of ``n``
iterations (one ``lax.scan``) called from Python until every start has stopped or the
iteration budget is spent, with a progress bar, per-chunk timings and Ctrl-C between chunks.
:func:`drive` is that loop, once.

The split follows optimistix's iterative solvers (``init`` / ``step`` / ``terminate`` /
``postprocess`` of ``AbstractIterativeSolver``, run by one ``iterative_solve`` loop): what an
estimator does in an iteration stays in the estimator (SPSA's gains, perturbations and
blocking; the gradient estimators' steps and stopping tests), and so does how its result is
built from the final state (``finalise`` / ``FitResult``); the driver only knows how to call a
chunk, read which starts are done, and stop. Unlike optimistix's ``while_loop`` the loop is on
the host, between compiled chunks, so that a progress bar can move, a checkpoint be written and
an interrupt keep the finished work.

Interrupts: a ``KeyboardInterrupt`` (Ctrl-C, or SIGTERM inside
:class:`~parasim_jax._interrupt.StopSignals`) that arrives while a chunk runs, or between two,
stops the loop; the chunk in flight is dropped, and :class:`ChunkedRun` holds the state and
history of the chunks that finished, with ``interrupted`` set. The driver never raises
:class:`~parasim_jax.Interrupted` itself: each caller decides, from ``completed`` and
``interrupted``, whether to return its result or raise ``Interrupted`` carrying it (as it did
before the driver).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ChunkedRun", "drive"]


@dataclasses.dataclass
class ChunkedRun:
    """What :func:`drive` returns.

    Attributes:
        state: the batched state after the last chunk that finished (the initial state if
            none did).
        history: the first rows and every finished chunk's rows, concatenated along the
            iteration axis (``axis`` of :func:`drive`).
        completed: iterations done, those before the call (``completed=``) included.
        interrupted: a ``KeyboardInterrupt`` stopped the loop (the chunk in flight was dropped).
        chunk_times: ``(iterations, seconds)`` per compiled call: ``(0, seconds)`` for ``init``
            (when ``init`` was given) and then one entry per finished chunk; the first of each
            includes its compilation. Appended to the list passed as ``chunk_times=``, if any.
        n_chunks: chunks that finished in this call.
    """

    state: Any
    history: Any
    completed: int
    interrupted: bool
    chunk_times: list
    n_chunks: int


def _concat(rows: list, axis: int):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=axis), *rows)


def drive(
    chunk: Callable[[Any, int], tuple[Any, Any]],
    *,
    budget: int,
    chunk_size: int,
    init: Callable[[], tuple[Any, Any]] | None = None,
    start: tuple[Any, Any] | None = None,
    completed: int = 0,
    axis: int = 0,
    done: Callable[[Any], Any] | None = None,
    progress: bool = False,
    desc: str | None = None,
    postfix: Callable[[Any], dict | None] | None = None,
    on_chunk: Callable[[Any, Any, int], None] | None = None,
    chunk_times: list | None = None,
) -> ChunkedRun:
    """Run a batch of starts in compiled chunks of iterations, from Python.

    Starts from ``init()`` (timed, blocked on, recorded as ``(0, seconds)``) or from ``start``;
    then, while fewer than ``budget`` iterations are done and not every start is done, calls
    ``chunk(state, n)`` with ``n = min(chunk_size, budget - completed)``, waits for it (so that a
    committed state is a finished one), and commits its state and rows in one assignment. After
    each committed chunk it records the chunk's time, moves the bar and calls ``on_chunk``.

    Args:
        chunk: ``chunk(state, n) -> (state, rows)``: ``n`` iterations of every start (a
            compiled function; ``n`` a Python int). ``rows`` has ``n`` entries along ``axis``.
        budget: the iterations asked for in all (``completed`` included) [iterations].
        chunk_size: iterations per chunk (``>= 1``); the last chunk may be shorter.
        init: ``init() -> (state, first_rows)``, the compiled initialisation of the batch. A
            ``KeyboardInterrupt`` in it propagates (there is no work to keep yet).
        start: ``(state, rows_so_far)`` instead of ``init``: a state initialised by the caller,
            or one resumed after ``completed`` iterations with its history so far.
        completed: iterations already done by ``start`` (a resumed run; the bar starts there).
        axis: the iteration axis of the rows (0 for one start, 1 for a batch ``(n_starts, k)``).
        done: ``done(state)`` -> which starts have stopped (a bool array, one per start); the
            loop ends when all have (checked before each chunk, so an all-done ``init`` runs
            none), and the bar shows ``stopped = n_done/n_starts``. ``None``: the starts never
            stop early (the budget alone ends the loop).
        progress: show a tqdm bar of ``budget`` iterations (``unit="it"``), started at
            ``completed``.
        desc: the bar's label.
        postfix: ``postfix(state)`` -> a dict for the bar's postfix (``None``: none), e.g. the
            best and median cost; the ``stopped`` count follows it.
        on_chunk: ``on_chunk(state, history, completed)`` after every committed chunk (a
            checkpoint). An ``OSError`` from it (a full disk) is warned about once and it is not
            called again; the run goes on.
        chunk_times: a list to append the timings to (else a new one).

    Returns:
        :class:`ChunkedRun` (state, history, completed, interrupted, chunk_times, n_chunks).

    Raises:
        ValueError: ``chunk_size < 1``, or not exactly one of ``init`` and ``start``.
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if (init is None) == (start is None):
        raise ValueError("give exactly one of init and start")
    times = [] if chunk_times is None else chunk_times
    if init is not None:
        t0 = time.perf_counter()
        state, first_rows = init()
        jax.block_until_ready(state)
        times.append((0, time.perf_counter() - t0))
    else:
        state, first_rows = start
    n_times = len(times)
    rows = [first_rows]
    n_chunks = 0
    interrupted = False
    checkpoint_failed = False
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=budget, initial=completed, desc=desc, unit="it")
    try:
        stopped = None if done is None else np.asarray(done(state))
        while completed < budget and not (stopped is not None and bool(np.all(stopped))):
            n = min(chunk_size, budget - completed)
            t0 = time.perf_counter()
            new_state, new_rows = chunk(state, n)
            jax.block_until_ready(new_state)
            rows.append(new_rows)
            state, completed, n_chunks = new_state, completed + n, n_chunks + 1  # one assignment: the commit
            times.append((n, time.perf_counter() - t0))
            stopped = None if done is None else np.asarray(done(state))
            if bar is not None:
                post = {} if postfix is None else dict(postfix(state) or {})
                if stopped is not None:
                    post["stopped"] = f"{int(np.sum(stopped))}/{stopped.size}"
                if post:
                    bar.set_postfix(post, refresh=False)
                bar.update(n)
            if on_chunk is not None and not checkpoint_failed:
                try:
                    on_chunk(state, _concat(rows, axis), completed)
                except OSError as e:  # a full disk must not stop the run: say it once
                    import warnings

                    warnings.warn(f"could not write the checkpoint ({e}); the run goes on without one", stacklevel=3)
                    checkpoint_failed = True
    except KeyboardInterrupt:  # keep the chunks that finished; the caller returns or raises Interrupted
        interrupted = True
        del rows[1 + n_chunks:]  # a chunk appended but not committed when the interrupt came
        del times[n_times + n_chunks:]
    finally:
        if bar is not None:
            bar.close()
    return ChunkedRun(state=state, history=_concat(rows, axis), completed=completed, interrupted=interrupted,
                      chunk_times=times, n_chunks=n_chunks)
