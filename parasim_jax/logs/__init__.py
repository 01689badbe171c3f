"""Real flight logs: readers (AltOS, generic CSV through a mapping), events, windows, ingest.

``ps.read_log(path, window="main")`` goes from a logger's file to a multi-rate
:class:`~parasim_jax.FlightData` of one canopy's descent in the launch site's NED frame, with
the day's atmosphere in its metadata; ``python -m parasim_jax.ingest LOG --output DIR`` does
the same from the shell and writes ``flight.csv``, ``flight.json``, ``ingest.json`` and
``figures/ingest.png``.
"""

from ._ingest import IngestOptions as IngestOptions, Ingested as Ingested, ingest as ingest
from ._readers import (
    RawLog as RawLog,
    Sensor as Sensor,
    read_altos as read_altos,
    read_generic as read_generic,
    read_mapping as read_mapping,
    read_raw_log as read_raw_log,
)
from ._write import write_ingest as write_ingest


def read_log(path, window="main", *, mapping=None, **options):
    """Read a logger's file and return the :class:`~parasim_jax.FlightData` of one descent.

    Shorthand for ``ingest(path, IngestOptions(window=window, **options), mapping=mapping).flight``;
    use :func:`ingest` for the report, the events and the figure.
    """
    return ingest(path, IngestOptions(window=window, **options), mapping=mapping).flight
