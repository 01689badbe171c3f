"""Shared fixtures. x64 is switched on by importing parasim_jax; seeds are fixed."""

import jax
import numpy as np
import pytest

import parasim_jax as ps

jax.config.update("jax_enable_x64", True)

RHO = 1.225


@pytest.fixture(scope="session")
def g12():
    return ps.G12()


@pytest.fixture(scope="session")
def still_air():
    return ps.ConstantWind()


def steady_descent_speed(system, rho=RHO, cd=0.8):
    """sqrt(2 m g / (rho S_ref C_d)) -- the analytic terminal speed."""
    return float(np.sqrt(2 * float(system.mass) * float(system.gravity) / (rho * float(system.S_ref) * cd)))
