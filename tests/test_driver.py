"""The one chunk / progress / interrupt loop of the estimators (``estimate/_driver.py``), on a toy
estimator: gradient descent on a quadratic, each start stopping once its gradient is small."""

import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from parasim_jax.estimate._driver import drive

CENTRE = jnp.array([0.3, -0.2])
CURVATURE = jnp.array([1.0, 4.0])
STEP, GTOL, BUDGET = 0.1, 1e-3, 40


def _step(s):
    g = CURVATURE * (s["z"] - CENTRE)
    z = jnp.where(s["done"], s["z"], s["z"] - STEP * g)
    it = s["iteration"] + (~s["done"]).astype(s["iteration"].dtype)
    done = s["done"] | (jnp.max(jnp.abs(CURVATURE * (z - CENTRE))) <= GTOL)
    return {"z": z, "iteration": it, "done": done}


def _row(s):
    return {"z": s["z"], "done": s["done"]}


@jax.jit
def _init(z0s):
    s = {"z": z0s, "iteration": jnp.zeros(z0s.shape[0], int), "done": jnp.zeros(z0s.shape[0], bool)}
    return s, jax.tree.map(lambda a: a[:, None], jax.vmap(_row)(s))


@partial(jax.jit, static_argnums=1)
def _chunk(s, n):
    """``n`` iterations of every start: one ``lax.scan``; rows ``(n_starts, n, ...)``."""
    def body(c, _):
        c = jax.vmap(_step)(c)
        return c, jax.vmap(_row)(c)

    s, rows = jax.lax.scan(body, s, None, length=n)
    return s, jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), rows)


# one start near its optimum (stops early), one far (runs out the budget), one in between
Z0 = jnp.array([[0.3002, -0.2001], [5.0, 4.0], [1.0, 0.5]])


def _run(chunk_size, **kw):
    kw.setdefault("init", lambda: _init(Z0))
    return drive(_chunk, budget=BUDGET, chunk_size=chunk_size, axis=1, done=lambda s: s["done"], **kw)


def _equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_chunks_give_the_iterates_of_one_big_chunk():
    whole = _run(BUDGET)
    assert whole.n_chunks == 1 and whole.completed == BUDGET and not whole.interrupted
    assert whole.history["z"].shape == (3, BUDGET + 1, 2)
    done = np.asarray(whole.state["done"])
    assert done[0] and not done.all()  # one start stopped, the others ran to the budget
    for size in (1, 3, 7):
        run = _run(size)
        assert run.completed == BUDGET and run.n_chunks == -(-BUDGET // size)
        _equal(run.state, whole.state)
        _equal(run.history, whole.history)
        assert [n for n, _ in run.chunk_times] == [0] + [size] * (BUDGET // size) + ([BUDGET % size] if BUDGET % size else [])


def test_all_starts_done_ends_the_loop_before_the_budget():
    z0 = Z0[:1]
    run = drive(_chunk, init=lambda: _init(z0), budget=BUDGET, chunk_size=2, axis=1, done=lambda s: s["done"])
    assert bool(run.state["done"][0]) and run.completed < BUDGET
    its = int(run.state["iteration"][0])
    assert run.completed == 2 * -(-its // 2)  # the chunk in which it stopped was the last
    # a batch that is done at the start runs no chunk at all
    s0, r0 = _init(z0)
    s0 = dict(s0, done=jnp.ones(1, bool))
    none = drive(_chunk, start=(s0, r0), budget=BUDGET, chunk_size=2, axis=1, done=lambda s: s["done"])
    assert none.completed == 0 and none.n_chunks == 0 and none.chunk_times == []


def test_an_interrupt_between_chunks_keeps_the_finished_work():
    full = _run(5)
    calls = [0]

    def interrupted_chunk(s, n):
        calls[0] += 1
        if calls[0] == 4:  # as if Ctrl-C came while the fourth chunk was in flight
            raise KeyboardInterrupt
        return _chunk(s, n)

    times = [("earlier", 1.0)]
    run = drive(interrupted_chunk, init=lambda: _init(Z0), budget=BUDGET, chunk_size=5, axis=1,
                done=lambda s: s["done"], chunk_times=times)
    assert run.interrupted and run.completed == 15 and run.n_chunks == 3
    assert run.chunk_times is times and [n for n, _ in times] == ["earlier", 0, 5, 5, 5]
    _equal(run.history, jax.tree.map(lambda a: a[:, :16], full.history))
    np.testing.assert_array_equal(np.asarray(run.state["z"]), np.asarray(full.history["z"][:, 15]))
    # resumed from there, the run ends where the unbroken one ends, bit for bit
    rest = drive(_chunk, start=(run.state, run.history), completed=run.completed, budget=BUDGET, chunk_size=5,
                 axis=1, done=lambda s: s["done"])
    _equal(rest.state, full.state)
    _equal(rest.history, full.history)
    # an interrupt in init propagates: there is no work to keep
    def bad_init():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        drive(_chunk, init=bad_init, budget=BUDGET, chunk_size=5)


class _Bar:
    made: list = []

    def __init__(self, total, initial=0, desc=None, unit=None):
        self.total, self.n, self.desc, self.unit = total, initial, desc, unit
        self.postfixes, self.closed = [], False
        _Bar.made.append(self)

    def set_postfix(self, post, refresh=True):
        self.postfixes.append(dict(post))

    def update(self, n):
        self.n += n

    def close(self):
        self.closed = True


def test_the_progress_bar(monkeypatch):
    import tqdm.auto

    monkeypatch.setattr(tqdm.auto, "tqdm", _Bar)
    _Bar.made.clear()
    run = _run(8, progress=True, desc="toy x3", postfix=lambda s: {"best": f"{float(jnp.min(s['z'][:, 0])):.3g}"})
    (bar,) = _Bar.made
    assert (bar.total, bar.desc, bar.unit, bar.closed) == (BUDGET, "toy x3", "it", True)
    assert bar.n == run.completed == BUDGET
    assert len(bar.postfixes) == run.n_chunks
    last = bar.postfixes[-1]
    assert list(last) == ["best", "stopped"]  # the caller's postfix, then the stopped count
    # the stopped count is out of the number of starts
    assert last["stopped"] == f"{int(np.sum(np.asarray(run.state['done'])))}/{Z0.shape[0]}"
    # a resumed run's bar starts where it was; no postfix without `done` and `postfix`
    _Bar.made.clear()
    s0, r0 = _init(Z0)
    drive(_chunk, start=(s0, r0), completed=30, budget=BUDGET, chunk_size=4, axis=1, progress=True)
    (bar,) = _Bar.made
    assert (bar.total, bar.n, bar.postfixes, bar.closed) == (BUDGET, BUDGET, [], True)


def test_a_failing_checkpoint_is_reported_once_and_the_run_goes_on():
    seen = []

    def on_chunk(state, history, completed):
        seen.append((completed, history["z"].shape[1]))
        raise OSError("disk full")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = _run(10, on_chunk=on_chunk)
    assert seen == [(10, 11)]  # called once, with the history so far; then no more
    assert run.completed == BUDGET and not run.interrupted
    assert len(caught) == 1 and "could not write the checkpoint (disk full)" in str(caught[0].message)
    ok = []
    _run(10, on_chunk=lambda s, h, c: ok.append(c))
    assert ok == [10, 20, 30, 40]


def test_bad_arguments():
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        _run(0)
    with pytest.raises(ValueError, match="exactly one of init and start"):
        drive(_chunk, budget=1, chunk_size=1)
    with pytest.raises(ValueError, match="exactly one of init and start"):
        drive(_chunk, init=lambda: _init(Z0), start=_init(Z0), budget=1, chunk_size=1)
