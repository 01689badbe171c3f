"""A stand-in for Ctrl-C: a chunk function that raises KeyboardInterrupt on chosen calls."""


def interrupt_on_calls(monkeypatch, module, name: str, calls) -> None:
    """Replace ``module.name`` (a compiled-chunk function) by one that raises
    ``KeyboardInterrupt`` on its calls numbered in ``calls`` (1-based) and runs the real one
    otherwise; the interrupt arrives before the chunk runs, as if it came while it was in flight."""
    real, count = getattr(module, name), [0]

    def chunk(*args, **kwargs):
        count[0] += 1
        if count[0] in calls:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, chunk)
