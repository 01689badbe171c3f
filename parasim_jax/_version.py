"""The package's version, ``parasim_jax.__version__`` (pyproject.toml's ``version``): a module of its
own, so that the modules that record it in their files (``_io``, ``data``, ``report``) need not
import the public API above them."""

__version__ = "0.1.0"
