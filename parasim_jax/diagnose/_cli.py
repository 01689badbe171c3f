"""Moved to :mod:`parasim_jax.cli.diagnose` (kept so that old imports work)."""

from ..cli.diagnose import DEFAULT_DATA as DEFAULT_DATA, build_parser as build_parser, main as main  # noqa: F401
