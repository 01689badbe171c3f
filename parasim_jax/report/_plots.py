"""Figures of one simulated flight (matplotlib, no pyplot state: safe under Agg and in threads).

Every function takes a single (not batched) :class:`parasim_jax.Trajectory` and returns a
:class:`matplotlib.figure.Figure` built without ``pyplot``, so nothing accumulates in
pyplot's figure registry; save it with ``fig.savefig(path)``. In a notebook, run
``%matplotlib inline`` once and a figure displays as the value of a cell.

Frames: NED (X north, Y east, Z down), so altitude above the datum is ``-Z``; plots show
altitude where a reader expects height.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
from matplotlib.figure import Figure

from .._simulate import Trajectory
from ..model._atmosphere import AbstractAtmosphere, ISA
from ..model._dynamics import STATE_NAMES, STATE_UNITS, flight_conditions
from ..model._system import ParachuteSystem
from ..model._wind import AbstractWind

_ANGLE_STATES = {"phi", "theta", "psi", "p", "q", "r"}
_STATE_LABELS = {
    "u": "u (body x)", "v": "v (body y)", "w": "w (body z)",
    "p": "p (roll rate)", "q": "q (pitch rate)", "r": "r (yaw rate)",
    "phi": "phi (roll)", "theta": "theta (pitch)", "psi": "psi (yaw)",
    "X": "X (north)", "Y": "Y (east)", "Z": "Z (down; altitude = -Z)",
}


def _single(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(traj, Trajectory):
        raise ValueError(f"expected a parasim_jax.Trajectory, got {type(traj).__name__}")
    ts = np.asarray(traj.ts)
    states = np.asarray(traj.states)
    if states.ndim != 2 or states.shape[1] != 12:
        raise ValueError(
            f"plots take one trajectory with states of shape (n, 12), got {states.shape}; "
            "index a batch first, e.g. jax.tree.map(lambda x: x[0], batch)"
        )
    return ts, states


def _status_suffix(traj: Trajectory) -> str:
    s = int(np.asarray(traj.status))
    return "" if s == 0 else f"  [status {s}: {traj.message()}]"


@eqx.filter_jit
def _fc_series(ts, states, system, wind, atmosphere):
    fc = jax.vmap(lambda t, y: flight_conditions(t, y, system, wind, atmosphere))(ts, states)
    return {
        "airspeed": fc.airspeed, "alpha_T": fc.alpha_T, "alpha": fc.alpha, "beta": fc.beta,
        "altitude": fc.altitude, "rho": fc.rho, "qbar": fc.qbar, "wind_ned": fc.wind_ned,
    }


def flight_condition_series(
    traj: Trajectory, system: ParachuteSystem, wind: AbstractWind, atmosphere: AbstractAtmosphere = ISA()
) -> dict[str, np.ndarray]:
    """Air-relative quantities at every saved sample (Eqns 8-11), as NumPy arrays.

    Returns:
        dict with ``airspeed`` [m/s], ``alpha_T``, ``alpha``, ``beta`` [rad], ``altitude``
        [m above mean sea level], ``rho`` [kg/m^3], ``qbar`` [Pa], each ``(n,)``, and
        ``wind_ned`` ``(n, 3)`` [m/s]. (Effects' wind changes are not included.)
    """
    _single(traj)
    out = _fc_series(traj.ts, traj.states, system, wind, atmosphere)
    return {k: np.asarray(v) for k, v in out.items()}


def plot_trajectory_3d(traj: Trajectory, *, title: str = "Trajectory") -> Figure:
    """3-D flight path: east (Y) and north (X) horizontally, altitude (-Z) up [m]."""
    ts, states = _single(traj)
    x_n, y_e, alt = states[:, 9], states[:, 10], -states[:, 11]
    fig = Figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(y_e, x_n, alt, color="C0", lw=1.8, label="path of B")
    ax.plot(y_e, x_n, np.zeros_like(alt), color="0.6", lw=1.0, ls="--", label="ground track (altitude 0)")
    ax.scatter([y_e[0]], [x_n[0]], [alt[0]], color="C2", s=40, label=f"release (t = {ts[0]:.0f} s)")
    ax.scatter([y_e[-1]], [x_n[-1]], [alt[-1]], color="C3", s=40, label=f"end (t = {ts[-1]:.0f} s)")
    # depth cues: a plumb line under the release point and under the end point
    for i in (0, -1):
        ax.plot([y_e[i]] * 2, [x_n[i]] * 2, [0.0, alt[i]], color="0.6", lw=0.8, ls=":")
    side_view_3d(ax, y_e, x_n)
    ax.set_title(title + _status_suffix(traj))
    ax.legend(loc="upper left", fontsize="small")
    fig.tight_layout()
    return fig


def plot_ground_track(
    traj: Trajectory, wind: AbstractWind | None = None, *, n_arrows: int = 8, title: str = "Ground track"
) -> Figure:
    """Plan view: Y east on the x-axis, X north on the y-axis [m], equal scales.

    With ``wind``, arrows along the track show the local horizontal wind (the direction the
    air moves toward), and the legend gives the mean wind speed and the compass direction
    it blows from.
    """
    ts, states = _single(traj)
    x_n, y_e = states[:, 9], states[:, 10]
    fig = Figure(figsize=(7, 6.5))
    ax = fig.add_subplot()
    ax.plot(y_e, x_n, color="C0", lw=1.8, label="ground track of B")
    ax.plot(y_e[0], x_n[0], "o", color="C2", label=f"release (t = {ts[0]:.0f} s)")
    ax.plot(y_e[-1], x_n[-1], "s", color="C3", label=f"end (t = {ts[-1]:.0f} s)")
    if wind is not None:
        idx = np.unique(np.linspace(0, len(ts) - 1, max(n_arrows, 2)).round().astype(int))
        w = np.asarray(jax.vmap(wind)(traj.ts[idx], traj.states[idx, 9:12]))
        span = max(np.ptp(x_n), np.ptp(y_e), 1.0)
        wmax = max(float(np.max(np.hypot(w[:, 0], w[:, 1]))), 1e-9)
        scale = 0.15 * span / wmax  # longest arrow about 15 % of the plot span
        ax.quiver(
            y_e[idx], x_n[idx], w[:, 1] * scale, w[:, 0] * scale, angles="xy", scale_units="xy", scale=1.0,
            color="C1", width=0.006, zorder=3,
        )
        mean = w[:, :2].mean(axis=0)
        speed = float(np.hypot(*mean))
        from_deg = (np.degrees(np.arctan2(mean[1], mean[0])) + 180.0) % 360.0
        ax.plot([], [], color="C1", lw=2, label="local wind (arrows point downwind)")
        # a compass-style arrow of the mean wind in the lower-left corner, in axes units
        if speed > 0:
            d = np.array([mean[1], mean[0]]) / speed  # (east, north) -> (x, y)
            c = np.array([0.12, 0.12])
            ax.annotate(
                "", xy=c + 0.07 * d, xytext=c - 0.07 * d, xycoords="axes fraction",
                arrowprops=dict(arrowstyle="-|>", color="C1", lw=2.5, mutation_scale=18),
            )
            ax.text(0.12, 0.215, f"mean wind {speed:.1f} m/s\nfrom {from_deg:.0f} deg", transform=ax.transAxes,
                    ha="center", va="bottom", fontsize="small", color="C1")
    ax.set_xlabel("Y east [m]")
    ax.set_ylabel("X north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title + _status_suffix(traj))
    fig.tight_layout()
    return fig


def plot_states(traj: Trajectory, *, title: str = "States") -> Figure:
    """All 12 states against time in a 4 x 3 grid (angles in deg, rates in deg/s)."""
    ts, states = _single(traj)
    fig = Figure(figsize=(12, 10))
    axes = fig.subplots(4, 3, sharex=True)
    for i, (name, unit) in enumerate(zip(STATE_NAMES, STATE_UNITS)):
        ax = axes.flat[i]
        y = states[:, i]
        if name in _ANGLE_STATES:
            y = np.degrees(y)
            unit = unit.replace("rad", "deg")
        ax.plot(ts, y, color=f"C{i // 3}")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.set_title(_STATE_LABELS[name], fontsize="medium")
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title + _status_suffix(traj))
    fig.tight_layout()
    return fig


def plot_flight_angles(
    traj: Trajectory,
    system: ParachuteSystem,
    wind: AbstractWind,
    atmosphere: AbstractAtmosphere = ISA(),
    *,
    conditions: dict | None = None,
    title: str = "Flight conditions",
) -> Figure:
    """Airspeed, total angle of attack, alpha, beta [deg], altitude [m] and density vs time.

    Args:
        traj, system, wind, atmosphere: the flight and the inputs it was simulated with.
        conditions: the result of :func:`flight_condition_series` if already computed.
    """
    ts, _ = _single(traj)
    fc = conditions if conditions is not None else flight_condition_series(traj, system, wind, atmosphere)
    panels = [
        (fc["airspeed"], "V [m/s]", "airspeed"),
        (np.degrees(fc["alpha_T"]), "alpha_T [deg]", "total angle of attack"),
        (np.degrees(fc["alpha"]), "alpha [deg]", "angle of attack"),
        (np.degrees(fc["beta"]), "beta [deg]", "side-slip angle"),
        (fc["altitude"], "altitude [m]", "altitude above mean sea level"),
        (fc["rho"], "rho [kg/m^3]", "air density"),
    ]
    return _panel_grid(ts, panels, (3, 2), (11, 8), title + _status_suffix(traj), n_colours=6)


def side_view_3d(ax, east, north) -> None:
    """Label a 3-D axes (east, north, altitude) and look across the mean drift, orthographically,
    so that the descent is seen from the side rather than end-on."""
    drift = np.array([east[-1] - east[0], north[-1] - north[0]])
    azim = np.degrees(np.arctan2(drift[1], drift[0])) - 90.0 if np.hypot(*drift) > 1e-6 else -60.0
    ax.view_init(elev=20.0, azim=azim)
    ax.set_proj_type("ortho")
    ax.set_xlabel("Y east [m]")
    ax.set_ylabel("X north [m]")
    ax.set_zlabel("altitude -Z [m]")


def plot_outputs(traj: Trajectory, *, title: str = "Measured outputs (Eqn 7)") -> Figure:
    """Positions (X north, Y east, altitude -Z) and NED ground velocities against time."""
    ts, _ = _single(traj)
    out = {k: np.asarray(v) for k, v in traj.outputs.items()}
    panels = [
        (out["X"], "X north [m]", "position north"),
        (out["Y"], "Y east [m]", "position east"),
        (-out["Z"], "altitude -Z [m]", "altitude above datum"),
        (out["Xdot"], "Xdot [m/s]", "velocity north"),
        (out["Ydot"], "Ydot [m/s]", "velocity east"),
        (out["Zdot"], "Zdot [m/s] (down)", "descent rate (Zdot, down +)"),
    ]
    return _panel_grid(ts, panels, (2, 3), (12, 6.5), title + _status_suffix(traj), n_colours=3)


def _panel_grid(ts, panels, shape, figsize, title: str, n_colours: int) -> Figure:
    """A grid of time-series panels ``(values, ylabel, title)`` sharing the time axis."""
    fig = Figure(figsize=figsize)
    axes = fig.subplots(*shape, sharex=True)
    for i, (ax, (y, ylabel, t_)) in enumerate(zip(axes.flat, panels)):
        ax.plot(ts, y, color=f"C{i % n_colours}")
        ax.set_ylabel(ylabel)
        ax.set_title(t_, fontsize="medium")
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    return fig
