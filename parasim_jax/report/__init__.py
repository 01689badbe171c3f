"""Figures, tables and run-folder writers for simulated and measured flights, studies and diagnoses.

Importing it selects no matplotlib backend (the CLIs select Agg themselves before drawing).
"""

from ._plots import (
    flight_condition_series as flight_condition_series,
    plot_flight_angles as plot_flight_angles,
    plot_ground_track as plot_ground_track,
    plot_outputs as plot_outputs,
    plot_states as plot_states,
    plot_trajectory_3d as plot_trajectory_3d,
)
# the study: its numbers are the estimate layer's (kept here, where they were public first)
from ..estimate._study_summary import effective_cd as effective_cd
from ..estimate._xcorr import cross_correlation as cross_correlation
from ._study_plots import (
    plot_convergence as plot_convergence,
    plot_cost_histogram as plot_cost_histogram,
    plot_errors as plot_errors,
    plot_fit as plot_fit,
    plot_ground_track_fit as plot_ground_track_fit,
    plot_trajectory_3d_fit as plot_trajectory_3d_fit,
    plot_wind_error_xcorr as plot_wind_error_xcorr,
)
from ._study_report import write_study_run as write_study_run
from ._compare_report import (
    compare_summary as compare_summary,
    compare_table as compare_table,
    plot_compare as plot_compare,
    write_compare_run as write_compare_run,
)
from ._diagnose_report import (
    plot_hint as plot_hint,
    plot_identifiability as plot_identifiability,
    plot_ladder as plot_ladder,
    plot_localisation_of as plot_localisation_of,
    plot_ranking as plot_ranking,
    plot_residuals as plot_residuals,
    plot_whiteness as plot_whiteness,
    plot_xcorr as plot_xcorr,
    truth_check as truth_check,
    write_diagnosis_run as write_diagnosis_run,
)
