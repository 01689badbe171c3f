"""Shared set-up of the benchmark scripts: the reference descent, the wind, timing helpers, machine info."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import parasim_jax as ps  # noqa: E402  (enables float64 before jax is used)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

RESULTS_DIR = Path(__file__).resolve().parent / "results"

T_END = 120.0  # s
N_OUT = 1201  # 10 Hz outputs on [0, 120] s
Y0 = np.array([0.0, 0.0, 8.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, -1000.0])  # 1000 m, near-steady descent
NOMINAL_THETA = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
# The paper's bound box of theta_1..theta_7 (cd_offset, cd_scale, cm_scale, a11, a15, a33, a55).
THETA_LO = np.array([0.4, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
THETA_HI = np.array([1.0, 1.5, 2.0, 3.0, 3.0, 3.0, 3.0])
SEED = 20240501


def output_times() -> jnp.ndarray:
    return jnp.linspace(0.0, T_END, N_OUT)


def reference_wind() -> ps.TimeTableWind:
    """A slowly varying time-table wind of a few m/s (north about 3 m/s, east about 1.5 m/s), 10 s knots."""
    t = np.linspace(0.0, T_END, 13)
    north = 3.0 + 1.0 * np.sin(2 * np.pi * t / 120.0)
    east = 1.5 * np.cos(2 * np.pi * t / 90.0)
    down = 0.2 * np.sin(2 * np.pi * t / 60.0)
    return ps.TimeTableWind.from_table(t, np.stack([north, east, down], axis=1))


def perturbed_initial_states(n: int, seed: int = SEED) -> np.ndarray:
    """``n`` copies of ``Y0`` with small random u0, v0 (+-0.5 m/s), phi0 and theta0 (+-0.05 rad)."""
    rng = np.random.default_rng(seed)
    y = np.tile(Y0, (n, 1))
    y[:, 0] += rng.uniform(-0.5, 0.5, n)
    y[:, 1] += rng.uniform(-0.5, 0.5, n)
    y[:, 6] += rng.uniform(-0.05, 0.05, n)
    y[:, 7] += rng.uniform(-0.05, 0.05, n)
    return y


def random_thetas(n: int, seed: int = SEED) -> np.ndarray:
    """``n`` parameter vectors drawn uniformly from the paper's bounds (fixed seed)."""
    rng = np.random.default_rng(seed)
    return THETA_LO + (THETA_HI - THETA_LO) * rng.random((n, 7))


def timed(fn, *args):
    """Wall time [s] of ``fn(*args)`` including ``jax.block_until_ready``, and the result."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, out


def repeat_timing(fn, *args, repeats: int):
    """First-call time and the list of ``repeats`` further (steady) times [s]."""
    first, out = timed(fn, *args)
    steady = [timed(fn, *args)[0] for _ in range(repeats)]
    return first, steady, out


def machine_info() -> dict:
    import diffrax
    import equinox
    import jaxlib
    import scipy

    def _git(*cmd):
        try:
            return subprocess.run(["git", *cmd], capture_output=True, text=True, timeout=10,
                                  cwd=Path(__file__).resolve().parents[1]).stdout.strip()
        except Exception:  # pragma: no cover - git missing
            return ""

    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "python": sys.version.split()[0],
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "diffrax": diffrax.__version__,
        "equinox": equinox.__version__,
        "scipy": scipy.__version__,
        "numpy": np.__version__,
        "parasim_jax": ps.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(_git("status", "--porcelain", "--", "parasim_jax")),
    }


def write_results(out_dir: Path, stem: str, res: dict, md: str, quick: bool = False) -> None:
    """Print the markdown report and save ``<stem>[_quick].json`` and ``.md`` in ``out_dir``."""
    print(md)
    suffix = "_quick" if quick else ""
    write_json(out_dir / f"{stem}{suffix}.json", res)
    (out_dir / f"{stem}{suffix}.md").write_text(md)


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)) + "\n")
