"""The persistent compilation cache (``parasim_jax/_cache.py``) and the callback-free programs
it needs (``_checks.py``, ``_simulate.py``, ``estimate/_cost.py``, ``estimate/_pool.py``).

JAX never writes a program holding a host callback to its persistent cache, and
``eqx.error_if`` raises through one; so parasim_jax's own programs must hold none while bad
input still gives a clear error (never a silent NaN).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import parasim_jax as ps
from parasim_jax import _cache
from parasim_jax._checks import library_checks_as_nan
from parasim_jax._simulate import INVALID_INPUT, _solve, step_size_controller
from parasim_jax.estimate._study import study_setup

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
Y0 = [0.0, 0.0, 8.4, 0, 0, 0, 0, 0, 0, 0, 0, -1000.0]
TS = np.linspace(0.0, 5.0, 11)


# --- where the cache goes --------------------------------------------------------------
def test_the_default_folder_honours_xdg_cache_home(tmp_path):
    d = _cache.cache_dir_from_env({"XDG_CACHE_HOME": str(tmp_path)})
    assert d.parent == tmp_path / "parasim_jax" / "jax"
    assert d.name == _cache.machine_tag() and d.name.startswith(os.uname().machine)
    home = _cache.cache_dir_from_env({})
    assert home.parent == Path.home() / ".cache" / "parasim_jax" / "jax"
    # a relative XDG_CACHE_HOME is invalid by the XDG spec and ignored
    assert _cache.cache_dir_from_env({"XDG_CACHE_HOME": "rel"}).parent == home.parent


@pytest.mark.parametrize("value", ["0", "off", "OFF", "false", "no", "none", ""])
def test_the_cache_can_be_switched_off(value, tmp_path):
    assert _cache.cache_dir_from_env({"PARASIM_JAX_CACHE": value, "XDG_CACHE_HOME": str(tmp_path)}) is None


def test_a_folder_can_be_given(tmp_path):
    env = {"PARASIM_JAX_CACHE": str(tmp_path / "c"), "XDG_CACHE_HOME": "/elsewhere"}
    assert _cache.cache_dir_from_env(env) == tmp_path / "c"
    assert _cache.cache_dir_from_env({"PARASIM_JAX_CACHE": "1", "XDG_CACHE_HOME": str(tmp_path)}).parent == \
        tmp_path / "parasim_jax" / "jax"


def test_prune_deletes_the_oldest_entries_down_to_half(tmp_path):
    for i in range(10):
        f = tmp_path / f"k{i}-cache"
        f.write_bytes(b"x" * 1000)
        os.utime(f, (1000 + i, 1000 + i))
    assert _cache._prune(tmp_path, 20_000) == 0  # under the cap: nothing
    assert _cache._prune(tmp_path, 8_000) == 6  # 10 kB > 8 kB: down to 4 kB, oldest first
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"k{i}-cache" for i in range(6, 10)]


def _child(code, env_update, tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PARASIM_JAX_CACHE", "JAX_COMPILATION_CACHE"))}
    env.update(env_update)
    env.setdefault("HOME", str(tmp_path))
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                         timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


_WHERE = """
    import json, jax, parasim_jax
    from parasim_jax import _cache
    print(json.dumps({"dir": jax.config.jax_compilation_cache_dir, "status": _cache.cache_status(),
                      "min_s": jax.config.jax_persistent_cache_min_compile_time_secs}))
"""


def test_importing_parasim_jax_sets_the_cache_as_asked(tmp_path):
    r = _child(_WHERE, {"XDG_CACHE_HOME": str(tmp_path / "xdg")}, tmp_path)
    assert Path(r["dir"]).parent == tmp_path / "xdg" / "parasim_jax" / "jax" and Path(r["dir"]).is_dir()
    assert r["min_s"] == 0.0
    r = _child(_WHERE, {"PARASIM_JAX_CACHE": "0", "XDG_CACHE_HOME": str(tmp_path / "xdg")}, tmp_path)
    assert r["dir"] is None and "switched it off" in r["status"]
    # a JAX cache the user set up is left alone, unless PARASIM_JAX_CACHE names a folder
    own = str(tmp_path / "own")
    r = _child(_WHERE, {"JAX_COMPILATION_CACHE_DIR": own, "XDG_CACHE_HOME": str(tmp_path / "xdg")}, tmp_path)
    assert r["dir"] == own and r["min_s"] == 1.0
    r = _child(_WHERE, {"JAX_COMPILATION_CACHE_DIR": own, "PARASIM_JAX_CACHE": str(tmp_path / "p")}, tmp_path)
    assert r["dir"] == str(tmp_path / "p")


# --- a second process loads the compiled programs --------------------------------------
_SIMULATE = f"""
    import json, logging
    import jax
    import parasim_jax as ps

    hits, refused = [], []

    class Log(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if msg.startswith("Persistent compilation cache hit for"):
                hits.append(msg.split("'")[1])
            if "because it uses host callbacks" in msg:
                refused.append(msg.split("'")[1])

    log = logging.getLogger("jax._src.compiler")
    log.addHandler(Log(logging.DEBUG))
    log.setLevel(logging.DEBUG)
    events = []
    jax.monitoring.register_event_listener(lambda event, **kw: events.append(event))
    tr = ps.simulate(ps.G12(), {Y0}, {TS.tolist()})
    print(json.dumps({{"hits": hits, "refused": refused, "hit_events": events.count("/jax/compilation_cache/cache_hits"),
                      "status": int(tr.status), "Z": tr["Z"].tolist(), "u": tr.states[:, 0].tolist()}}))
"""


def test_a_second_process_loads_simulates_program_from_the_cache(tmp_path):
    env = {"PARASIM_JAX_CACHE": str(tmp_path / "cache")}
    first = _child(_SIMULATE, env, tmp_path)
    assert first["status"] == 0 and first["refused"] == [] and "jit__solve" not in first["hits"]
    assert any(p.name.endswith("-cache") for p in (tmp_path / "cache").iterdir())
    second = _child(_SIMULATE, env, tmp_path)
    assert "jit__solve" in second["hits"] and second["hit_events"] >= 1
    assert second["Z"] == first["Z"] and second["u"] == first["u"]  # bit for bit
    off = _child(_SIMULATE, {"PARASIM_JAX_CACHE": "0"}, tmp_path)
    assert off["hits"] == [] and off["hit_events"] == 0 and off["Z"] == first["Z"]


# --- no host callbacks in parasim_jax's own programs -----------------------------------
def _has_callback(lowered) -> bool:
    return "callback" in lowered.as_text()


@pytest.fixture(scope="module")
def cost():
    data = ps.read_flight_data(DATA).subset(t_max=10.0)
    space, cost, z0, _ = study_setup(data, ps.PAPER_CHANNELS, 3, 0)
    return cost, jnp.asarray(z0)


def test_the_study_programs_hold_no_host_callback(cost):
    c, z = cost
    pooled = eqx.filter_jit(lambda c, z: c.normalised.evaluate_batch(z)).lower(c, z)
    vmapped = eqx.filter_jit(lambda c, z: jax.vmap(c.normalised)(z)).lower(c, z)
    grad = eqx.filter_jit(lambda c, z: jax.grad(c.normalised)(z[0])).lower(c, z)
    assert not _has_callback(pooled) and not _has_callback(vmapped) and not _has_callback(grad)
    # the control: simulate inside a user's jit, on traced inputs, keeps its raising checks
    user = jax.jit(lambda m, y0: ps.simulate(ps.G12(mass=m), y0, jnp.asarray(TS)).states).lower(1060.0, jnp.asarray(Y0))
    assert _has_callback(user)


def test_simulates_own_solve_holds_no_host_callback():
    system, ts = ps.G12(), jnp.asarray(TS)
    solver = diffrax.Tsit5()
    lowered = _solve.lower(system, jnp.asarray(Y0), ts, ts[0], ps.ModelParams(), ps.ConstantWind(), ps.ISA(), (),
                           solver, step_size_controller(solver, None, 1e-6, 1e-6),
                           diffrax.RecursiveCheckpointAdjoint(), 8192, None)
    assert not _has_callback(lowered)


# --- bad input is still a clear error ---------------------------------------------------
def test_traced_bad_inputs_still_raise_clear_errors():
    run = jax.jit(lambda m, y0, ts, t0: ps.simulate(ps.G12(mass=m), y0, ts, t0=t0).states)
    y0, ts = jnp.asarray(Y0), jnp.asarray(TS)
    # (another program than simulate's own, so equal to rounding only)
    np.testing.assert_allclose(run(1060.0, y0, ts, 0.0), ps.simulate(ps.G12(mass=1060.0), Y0, TS, t0=0.0).states,
                               rtol=1e-12)
    with pytest.raises(Exception, match="ParachuteSystem.mass must be finite and > 0"):
        jax.block_until_ready(run(-1.0, y0, ts, 0.0))
    with pytest.raises(Exception, match=r"y0 \(initial state\) contains NaN or inf"):
        jax.block_until_ready(run(1060.0, y0.at[4].set(jnp.inf), ts, 0.0))
    with pytest.raises(Exception, match="must be strictly increasing"):
        jax.block_until_ready(run(1060.0, y0, ts.at[3].set(0.1), 0.0))
    with pytest.raises(Exception, match="t0 is after the first sample time"):
        jax.block_until_ready(run(1060.0, y0, ts, 1.0))


def test_concrete_bad_inputs_raise_before_the_compiled_solve(g12):
    with pytest.raises(ValueError, match="dt0 must be finite and > 0"):
        ps.simulate(g12, Y0, TS, dt0=-0.1)
    bad = eqx.tree_at(lambda s: s.S_ref, g12, -1.0)  # tree_at skips __check_init__
    with pytest.raises(ValueError, match="ParachuteSystem.S_ref must be finite and > 0"):
        ps.simulate(bad, Y0, TS)


def test_a_cost_reports_a_bad_traced_input_as_a_failure_not_a_nan(cost):
    c, z = cost
    theta = jax.vmap(c.space.from_normalised)(z)
    i_z0 = c.space.index("Z0") if "Z0" in c.space.names else None
    assert i_z0 is not None
    bad = theta.at[1, i_z0].set(jnp.nan).at[2, i_z0].set(-1e6)  # NaN, and far above the atmosphere
    h, status = jax.jit(jax.vmap(c.value_and_status))(bad)
    h, status = np.asarray(h), np.asarray(status)
    assert np.isfinite(h[0]) and status[0] == 0
    assert np.all(h[1:] == np.inf) and np.all(status[1:] == INVALID_INPUT)
    assert "initial state is NaN" in ps.STATUS_MESSAGES[INVALID_INPUT]
    pooled = np.asarray(jax.jit(lambda c, th: ps.estimate._pool.pooled_costs(c, th))(c, bad))
    np.testing.assert_allclose(pooled[0], h[0], rtol=1e-10)
    assert np.all(pooled[1:] == np.inf)
    # a bad system reached through tree_at inside a compiled cost: also +inf, not NaN
    neg = jax.jit(lambda m, th: eqx.tree_at(lambda k: k.system.mass, c, m).value_and_status(th))
    h_neg, s_neg = neg(-5.0, theta[0])
    assert float(h_neg) == np.inf and int(s_neg) == INVALID_INPUT


def test_a_cost_checks_its_fixed_inputs_when_built(cost):
    c, _ = cost
    import dataclasses

    with pytest.raises(ValueError, match="PEMCost.ts .* must be strictly increasing"):
        dataclasses.replace(c, ts=c.ts[::-1])


def test_library_checks_as_nan_restores_equinox_mode():
    from equinox import _errors

    assert _errors.EQX_ON_ERROR == "raise"
    with pytest.raises(RuntimeError):
        with library_checks_as_nan():
            assert _errors.EQX_ON_ERROR == "nan"
            raise RuntimeError("inside")
    assert _errors.EQX_ON_ERROR == "raise"
    # diffrax's own checks (here SaveAt.ts increasing) become NaN, not a callback: where ours
    # are not made (a cost's traced ts, checked when the cost was built) the status says so
    from parasim_jax._simulate import _simulate

    def run(ts):
        return _simulate(ps.G12(), jnp.asarray(Y0), ts, params=ps.ModelParams(), wind=ps.ConstantWind(),
                         atmosphere=ps.ISA(), effects=(), t0=None, solver=diffrax.Tsit5(), rtol=1e-6, atol=1e-6,
                         max_steps=8192, dt0=None, stepsize_controller=None,
                         adjoint=diffrax.RecursiveCheckpointAdjoint(), raise_traced=False)

    lowered = jax.jit(run).lower(jnp.asarray(TS))
    assert not _has_callback(lowered)
    good, bad = jax.jit(run)(jnp.asarray(TS)), jax.jit(run)(jnp.asarray(TS).at[3].set(0.1))
    assert int(good.status) == 0 and int(bad.status) != 0 and not np.all(np.isfinite(np.asarray(bad.states)))
