"""The quantities Eqn 19 estimates: theta_1..theta_7 and the 12 initial states, their names, the
paper's bounds and plain-words descriptions.

One table for the package: :mod:`parasim_jax.estimate` builds its parameter spaces from it and
:mod:`parasim_jax.data` writes and checks the synthetic truth with it (both re-export the names).
"""

from __future__ import annotations

from ._dynamics import STATE_NAMES
from ._system import ModelParams

#: theta_1..theta_7, in order (:attr:`ModelParams.NAMES`).
MODEL_PARAMETER_NAMES = ModelParams.NAMES
#: The 12 initial states: ``u0`` ... ``Z0``.
INITIAL_STATE_NAMES = tuple(f"{n}0" for n in STATE_NAMES)

# The paper's bounds (Results section) and the unmodified model's values.
PAPER_BOUNDS = {
    "cd_offset": (0.4, 1.0),
    "cd_scale": (0.0, 1.5),
    "cm_scale": (0.5, 2.0),
    "a11_scale": (0.0, 3.0),
    "a15_scale": (0.0, 3.0),
    "a33_scale": (0.0, 3.0),
    "a55_scale": (0.0, 3.0),
}
DESCRIPTIONS = {
    "cd_offset": "theta_1, C_d offset (Eqn 16)",
    "cd_scale": "theta_2, C_d* scale factor (Eqn 16)",
    "cm_scale": "theta_3, C_m* scale factor (Eqn 17)",
    "a11_scale": "theta_4, A11 scale factor (Eqn 18a)",
    "a15_scale": "theta_5, A15 scale factor (Eqn 18b)",
    "a33_scale": "theta_6, A33 scale factor (Eqn 18c)",
    "a55_scale": "theta_7, A55 scale factor (Eqn 18d)",
}
