"""Stopping a long run by hand (Ctrl-C) without losing what it has done."""

from __future__ import annotations


class Interrupted(KeyboardInterrupt):
    """A long run was interrupted (Ctrl-C) and stopped between two compiled chunks.

    It is a ``KeyboardInterrupt``, so a script or notebook cell still stops; but the work is
    not lost: :attr:`result` is what the function returns after the ``completed``
    iterations that finished (the chunk in flight when the interrupt came is dropped).
    ``python -m parasim_jax.run`` catches it and writes its run folder from the result.

    Example::

        try:
            result = ps.run_study(data, config)
        except ps.Interrupted as stop:
            result = stop.result  # the estimates after stop.completed iterations

    Attributes:
        result: the partial result (:class:`~parasim_jax.SPSAResult`,
            :class:`~parasim_jax.StudyResult` or :class:`~parasim_jax.FitResult`).
        completed: iterations done.
        requested: iterations asked for.
    """

    def __init__(self, result, completed: int, requested: int):
        super().__init__(f"interrupted after {completed} of {requested} iterations; the result so far is in "
                         "the exception's .result")
        self.result = result
        self.completed = int(completed)
        self.requested = int(requested)


class StopSignals:
    """Ctrl-C and SIGTERM for the length of a command-line run (a context manager).

    Inside it, SIGTERM (what batch schedulers and ``docker stop`` send) acts like Ctrl-C:
    the **first** SIGINT or SIGTERM raises ``KeyboardInterrupt`` where the program is, so the
    compiled-chunk loops stop between two chunks and keep the finished ones
    (:class:`Interrupted`). Every **later** signal is recorded and reported on stderr but not
    raised, so a second Ctrl-C cannot throw away the finished work while it is written; a
    writer sees it in :attr:`received` and skips what is left to draw (the figures), never
    the numbers. Inside :meth:`hold` even the first signal is only recorded.

    Where Python cannot raise -- the signal arrived inside a garbage-collector callback (JAX
    has one) or a ``__del__`` -- the ``KeyboardInterrupt`` would be swallowed ("Exception
    ignored in ...") and the run go on as if no signal had come; so it is caught by
    ``sys.unraisablehook`` and the signal delivered again, to be raised at the next place that
    can (at most ``MAX_REDELIVERIES`` times).

    On exit the previous handlers are restored. Outside the main thread (where Python
    cannot install handlers) it does nothing.

    Attributes:
        received: the names of the signals that arrived (``["SIGTERM"]``), in order.
    """

    MAX_REDELIVERIES = 20

    def __init__(self, stream=None):
        self.received: list[str] = []
        self._stream = stream
        self._hold = 0
        self._previous: dict = {}
        self._hook = None  # the sys.unraisablehook it replaced
        self._redeliver = 0  # swallowed interrupts delivered again
        self._pending = False

    def __enter__(self) -> "StopSignals":
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            import sys

            for s in (signal.SIGINT, signal.SIGTERM):
                self._previous[s] = signal.getsignal(s)
                signal.signal(s, self._handle)
            self._hook, sys.unraisablehook = sys.unraisablehook, self._unraisable
        return self

    def __exit__(self, *exc) -> None:
        import signal
        import sys

        for s, h in self._previous.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)
        self._previous.clear()
        if self._hook is not None:
            sys.unraisablehook, self._hook = self._hook, None
        if self.received:  # a stopped run is ending: one more Ctrl-C must not break the exit (JAX's atexit
            import atexit  # clean-up, which takes a while) with a traceback after the work is written

            atexit.unregister(_ignore_signals)
            atexit.register(_ignore_signals)  # runs first (last registered)

    def _unraisable(self, u) -> None:
        """A KeyboardInterrupt of ours that Python swallowed: deliver its signal again, from
        another thread a moment later, so that it is raised after this hook has returned."""
        import os
        import signal
        import threading
        import time

        if (isinstance(u.exc_value, KeyboardInterrupt) and self.received and self._previous
                and self._redeliver < self.MAX_REDELIVERIES):
            self._redeliver += 1
            self._pending = True
            signum, pid = signal.Signals[self.received[0]], os.getpid()
            def again():
                time.sleep(0.01)
                if self._previous:  # still installed (the run has not ended meanwhile)
                    os.kill(pid, signum)

            threading.Thread(target=again, daemon=True).start()
            return
        (self._hook or __import__("sys").__unraisablehook__)(u)

    @property
    def interrupted(self) -> bool:
        """Whether any signal arrived."""
        return bool(self.received)

    def _handle(self, signum, frame) -> None:
        import signal
        import sys

        name = signal.Signals(signum).name
        if self._pending:  # the first signal again, after Python swallowed its KeyboardInterrupt
            self._pending = False
            if not self._hold:
                raise KeyboardInterrupt(name)
            return
        self.received.append(name)
        if self._hold or len(self.received) > 1:
            print(f"{name} received: finishing writing the work done first (kill -9 stops at once, "
                  "losing what is not written)", file=self._stream or sys.stderr, flush=True)
            return
        raise KeyboardInterrupt(name)

    def hold(self):
        """A context in which signals are recorded but never raised (for writing the numbers)."""
        import contextlib

        @contextlib.contextmanager
        def held():
            self._hold += 1
            try:
                yield self
            finally:
                self._hold -= 1

        return held()


def _ignore_signals() -> None:
    """At exit, after a stopped run: SIGINT and SIGTERM ignored while the interpreter shuts down."""
    import signal

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


class NoSignals(StopSignals):
    """A :class:`StopSignals` that installs nothing (for library callers of the writers)."""

    def __enter__(self) -> "NoSignals":
        return self
