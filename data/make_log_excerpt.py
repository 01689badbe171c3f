"""Make the bundled real-log excerpt ``data/logs/prometheus_2022_telemetrum.csv``.

The source is the AltOS TeleMetrum export ``TeleMetrum-serial-5115-flight-0001.csv`` of the
Western Engineering Rocketry Team's "Prometheus" flight at Spaceport America Cup, 24 June
2022, as published in the RocketPy repository (``data/rockets/prometheus/``, MIT licence: see
``data/logs/LICENSE-RocketPy.txt``). The excerpt keeps every row (the whole flight, with the
logger's repeated rows: they are part of what a reader must handle) and the columns the
ingest uses; it drops the 32 per-satellite signal columns, the pyro and battery voltages and
the pad-distance columns. Values are copied as text, untouched.

Usage: ``python data/make_log_excerpt.py PATH/TO/TeleMetrum-serial-5115-flight-0001.csv``
"""

import csv
import hashlib
import sys
from pathlib import Path

KEEP = ("version", "serial", "flight", "call", "time", "state", "state_name", "acceleration", "pressure", "altitude",
        "height", "speed", "temperature", "nsat", "latitude", "longitude", "altitude", "year", "month", "day", "hour",
        "minute", "second", "pdop", "hdop", "vdop")
OUT = Path(__file__).resolve().parent / "logs" / "prometheus_2022_telemetrum.csv"


def main(src: str) -> None:
    with open(src, newline="") as f:
        rows = list(csv.reader(f))
    header = [h.strip().lstrip("#") for h in rows[0]]
    # the first 'altitude' is barometric, the second (after longitude) GPS: keep both, in order
    idx, seen = [], {}
    for name in KEEP:
        start = seen.get(name, -1) + 1
        j = header.index(name, start)
        seen[name] = j
        idx.append(j)
    with open(OUT, "w", newline="") as f:
        f.write("#" + ",".join(KEEP) + "\n")
        for r in rows[1:]:
            f.write(",".join(r[j] for j in idx) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(rows) - 1} rows, sha256 "
          f"{hashlib.sha256(OUT.read_bytes()).hexdigest()[:16]})")


if __name__ == "__main__":
    main(sys.argv[1])
