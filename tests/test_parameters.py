import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax.estimate._parameters import Parameter, ParameterSpace, paper_parameters

FIRST = {"X": 10.0, "Y": -5.0, "Z": -1100.0, "Xdot": 3.0, "Ydot": -1.0, "Zdot": 8.3}


def test_paper_space_has_the_19_unknowns_of_eqn_19_with_the_papers_bounds():
    sp = paper_parameters(FIRST)
    assert len(sp) == 19
    assert sp.names[:7] == ("cd_offset", "cd_scale", "cm_scale", "a11_scale", "a15_scale", "a33_scale", "a55_scale")
    assert sp.names[7:] == ("u0", "v0", "w0", "p0", "q0", "r0", "phi0", "theta0", "psi0", "X0", "Y0", "Z0")
    assert (sp["cd_offset"].lower, sp["cd_offset"].upper) == (0.4, 1.0)
    assert (sp["cd_scale"].lower, sp["cd_scale"].upper) == (0.0, 1.5)
    assert (sp["cm_scale"].lower, sp["cm_scale"].upper) == (0.5, 2.0)
    for n in ("a11_scale", "a15_scale", "a33_scale", "a55_scale"):
        assert (sp[n].lower, sp[n].upper) == (0.0, 3.0)
    # initial-condition boxes are centred on the first measured sample
    assert sp["Z0"].nominal == -1100.0 and sp["Z0"].lower == -1120.0 and sp["Z0"].upper == -1080.0
    assert sp["w0"].nominal == 8.3 and sp["u0"].nominal == 3.0
    assert sp["Z0"].unit == "m" and sp["w0"].unit == "m/s" and sp["cd_scale"].unit == "-"
    # the yaw rate's box defaults to the other rates' and can be narrowed on its own
    assert (sp["r0"].lower, sp["r0"].upper) == (-0.3, 0.3)
    narrow = paper_parameters(FIRST, yaw_rate_bound=0.02)
    assert (narrow["r0"].lower, narrow["r0"].upper) == (-0.02, 0.02) and narrow["q0"].upper == 0.3
    with pytest.raises(ValueError, match="positive"):
        paper_parameters(FIRST, yaw_rate_bound=0.0)


def test_normalisation_maps_the_box_to_the_unit_cube_and_back():
    sp = paper_parameters(FIRST)
    np.testing.assert_allclose(sp.to_normalised(sp.lower), 0.0, atol=1e-15)
    np.testing.assert_allclose(sp.to_normalised(sp.upper), 1.0, atol=1e-15)
    z = np.random.default_rng(1).uniform(size=19)
    np.testing.assert_allclose(sp.to_normalised(sp.from_normalised(z)), z, atol=1e-12)
    # c = 0.01 in normalised units is 1 % of every range: 0.4 m on Z0, 0.03 on a11_scale
    dz = np.full(19, 0.01)
    d = np.asarray(sp.from_normalised(dz) - sp.from_normalised(np.zeros(19)))
    assert d[sp.index("Z0")] == pytest.approx(0.4) and d[sp.index("a11_scale")] == pytest.approx(0.03)


def test_assemble_builds_model_params_initial_state_and_effects():
    class Bias(ps.AbstractEffect):
        force: jax.Array = 0.0

    sp = paper_parameters(FIRST).extend([Parameter("bias.force", "N", 0.0, -100.0, 100.0)])
    theta = sp.nominal.copy()
    theta[sp.index("cd_scale")] = 0.7
    theta[sp.index("bias.force")] = 12.5
    params, y0, effects = sp.assemble(jnp.asarray(theta), effects={"bias": Bias()})
    assert float(params.cd_scale) == pytest.approx(0.7)
    assert float(params.cd_offset) == 0.0
    np.testing.assert_allclose(y0, [3.0, -1.0, 8.3, 0, 0, 0, 0, 0, 0, 10.0, -5.0, -1100.0])
    assert float(effects[0].force) == pytest.approx(12.5)


def test_subset_space_takes_the_rest_from_fixed():
    full = paper_parameters(FIRST)
    sub = full.select(["cd_offset", "cd_scale"])
    params, y0, _ = sub.assemble(jnp.array([0.5, 0.3]), fixed=full)
    assert float(params.cd_offset) == 0.5 and float(params.a11_scale) == 1.0
    assert float(y0[11]) == -1100.0


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: Parameter("cd_scale", "-", 1.0, 2.0, 1.0), "below upper"),
        (lambda: Parameter("cd_scale", "-", float("nan"), 0.0, 1.0), "finite"),
        (lambda: ParameterSpace((Parameter("cd_scale", "-", 1, 0, 2), Parameter("cd_scale", "-", 1, 0, 2))), "duplicate"),
        (lambda: ParameterSpace((Parameter("drag", "-", 1, 0, 2),)), "unknown parameter 'drag'"),
        (lambda: paper_parameters({"X": 0.0}), "first sample"),
    ],
)
def test_bad_parameter_definitions_raise(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_effect_parameter_without_its_effect_is_an_error():
    sp = ParameterSpace((Parameter("glide.cl", "-", 0.0, -1.0, 1.0),))
    with pytest.raises(ValueError, match="names effect 'glide'"):
        sp.assemble(jnp.array([0.1]), effects={})
