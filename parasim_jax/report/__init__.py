"""Figures (and, later, tables and run-folder writers) for simulated and measured flights."""

from ._plots import (
    flight_condition_series as flight_condition_series,
    plot_flight_angles as plot_flight_angles,
    plot_ground_track as plot_ground_track,
    plot_outputs as plot_outputs,
    plot_states as plot_states,
    plot_trajectory_3d as plot_trajectory_3d,
)
