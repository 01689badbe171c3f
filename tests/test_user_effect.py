"""A user-written effect (one the library does not have) through the whole missing-physics
loop: found among library candidates, added, residuals white, cost at the noise floor.

In its own file (it needs none of ``test_diagnose.py``'s session fixture) so that pytest-xdist
runs it on the other worker, beside the diagnosis fixture rather than after it.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import pytest

import parasim_jax as ps
from parasim_jax.data import make_synthetic_flight, noise_floor


@pytest.mark.slow  # a full diagnose-and-ladder scenario (185 s); the notebooks run the loop in the default suite
def test_user_written_effect_goes_through_the_whole_loop():
    # An effect the library does not have: the canopy disreefs at t = 40 s, adding drag.
    class Disreef(ps.AbstractEffect):
        """Extra drag dC_d after the reefing line is cut at ``t_cut`` (smooth over 2 s)."""

        extra_cd: jnp.ndarray = eqx.field(default=0.0, converter=jnp.asarray)
        t_cut: jnp.ndarray = eqx.field(default=40.0, converter=jnp.asarray)
        parameters = {"extra_cd": ("-", -0.3, 0.3, "drag coefficient added after the cut")}

        def force_moment(self, t, state, fc, system):
            dcd = self.extra_cd * 0.5 * (1.0 + jnp.tanh((t - self.t_cut) / 4.0))
            F = -0.5 * fc.rho * fc.airspeed * system.S_ref * dcd * fc.v_air
            return F, jnp.cross(system.R_CB, F)

    data, truth = make_synthetic_flight(seed=11, effects={"disreef": Disreef(extra_cd=0.08)})
    cands = {"disreef": Disreef(), **ps.effect_library(["wind_bias", "updraft", "density"])}
    diag = ps.diagnose(data, cands, add=["disreef"], progress=False)
    assert not diag.nominal.residuals.passes
    assert diag.found and diag.found[0] == "disreef", diag.verdict
    after = diag.ladder[-1]
    # the nominal fit absorbs much of the step in its C_d (so the drop is modest), but the
    # Z/Zdot residuals are coloured until the effect is added
    assert after.residuals.passes and after.pem_cost < diag.nominal.pem_cost
    floor = noise_floor(truth, diag.search.pem_weights, len(data.t))
    assert after.pem_cost <= 1.10 * floor
    v, _, se = diag.candidates["disreef"].estimates["disreef.extra_cd"]
    assert abs(v - 0.08) <= 3 * se
