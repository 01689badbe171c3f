"""The command-line tools, one module each, sharing :mod:`parasim_jax.cli._common`.

``run``, ``compare``, ``diagnose``, ``ingest``, ``descent`` and ``simulate`` live here; each keeps
its ``python -m parasim_jax.<name>`` (``simulate``: ``python -m parasim_jax.simulate_cli``) and
its console command ``parasim-<name>``. No library module imports this package
(``tests/test_layering.py``).
"""
