"""The command-line tools, one module each, sharing :mod:`parasim_jax.cli._common`.

``python -m parasim_jax.ingest`` (:mod:`parasim_jax.cli.ingest`) is the first to live here;
``run``, ``compare``, ``diagnose`` and ``simulate_cli`` keep their ``python -m`` names.
"""
