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
