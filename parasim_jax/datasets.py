"""The bundled datasets, found the same way in a source checkout and in an installed package.

    >>> from parasim_jax import datasets
    >>> datasets.path("synthetic_g12.csv")                       # doctest: +SKIP
    PosixPath('.../synthetic_g12.csv')
    >>> "logs/prometheus_2022_telemetrum.csv" in datasets.files()
    True

The files are the repository's ``data/`` folder (its CSV, JSON, README and licence files;
``data/README.md`` says where every number comes from). An installed wheel carries them as
package data in ``parasim_jax/_data/`` (``pyproject.toml`` maps that package onto ``data/``);
a source checkout (an editable install, or the repository on ``sys.path``) reads ``data/``
itself, so the paths are the repository's files. The CLIs take their default inputs from here.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["files", "path", "root"]

#: The kinds of file that are data (and go into the wheel); the generator scripts are not data.
SUFFIXES = (".csv", ".json", ".md", ".txt")


def root() -> Path:
    """The folder that holds the bundled datasets.

    The installed package data (``parasim_jax/_data``, found through :mod:`importlib.resources`)
    if there is any, else the ``data/`` folder of the source checkout that holds this package.
    Raises :class:`FileNotFoundError` when neither is there (an install without its data).
    """
    installed = resources.files("parasim_jax").joinpath("_data")
    if isinstance(installed, Path) and installed.is_dir():
        return installed
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / "pyproject.toml").is_file() and (checkout / "data").is_dir():
        return checkout / "data"
    if not isinstance(installed, Path):  # e.g. imported from a zip archive
        raise FileNotFoundError(f"the bundled datasets are inside {installed!r}, not in a folder; "
                                "install parasim_jax unzipped (pip install) to use them")
    raise FileNotFoundError(f"no bundled datasets: neither {installed} (an installed parasim_jax) nor "
                            f"{checkout / 'data'} (a source checkout) exists; reinstall parasim_jax")


def files() -> list[str]:
    """Every bundled dataset file, as sorted ``/``-separated names relative to :func:`root`
    (e.g. ``"synthetic_g12.csv"``, ``"hidden_effects/wind_shear.csv"``)."""
    base = root()
    return sorted(p.relative_to(base).as_posix() for p in base.rglob("*")
                  if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts)


def path(name: str) -> Path:
    """The path of the bundled file ``name`` (as :func:`files` lists it, e.g. ``"synthetic_g12.csv"``
    or ``"logs/prometheus_2022_telemetrum.csv"``).

    Raises :class:`FileNotFoundError` naming the available files when there is no such file.
    """
    names = files()
    key = Path(str(name)).as_posix()
    if key not in names:
        raise FileNotFoundError(f"no bundled dataset {name!r} in {root()}; available: {', '.join(names)}")
    return root() / key
