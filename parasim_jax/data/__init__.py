"""Flight-data and input-file I/O with validation (CSV + JSON sidecar, see DESIGN.md)."""

from ._wind_io import load_wind_csv as load_wind_csv
