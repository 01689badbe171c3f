"""Write the notebooks in this folder from the cell sources below (saved without outputs).

Usage: ``python notebooks/make_notebooks.py``. Edit the cells here, not in the .ipynb, so
that the notebooks stay reviewable and output-free in version control; the test suite
(``tests/test_notebooks_and_cli.py``) executes every notebook in this folder.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent
KERNELSPEC = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}


def md(text: str):
    return new_markdown_cell(text.strip("\n"))


def code(text: str):
    return new_code_cell(text.strip("\n"))


SIMULATE_G12_DROP = [
    md(r"""
# Simulating a G-12 cargo-parachute drop

This notebook runs the NPS 6-DOF parachute model of Kothandaraman & Rotea (*J. Aircraft* 42(5), 2005,
Eqns 1-18) for a representative **G-12** (64 ft flat circular canopy, 1,000 kg load) released at
1,000 m through a slowly varying wind, and shows the results with `parasim_jax.report`.

**The model.** The parachute and payload are one rigid, axisymmetric body. The state has 12 entries

| index | name | meaning | unit |
|---|---|---|---|
| 0-2 | `u, v, w` | velocity of the reference point B over the ground, in body axes | m/s |
| 3-5 | `p, q, r` | body angular rates | rad/s |
| 6-8 | `phi, theta, psi` | 3-2-1 Euler angles (roll, pitch, yaw) | rad |
| 9-11 | `X, Y, Z` | position of B in the inertial frame | m |

The forces are gravity, aerodynamic drag `C_d(alpha_T)` acting at the canopy centroid and a restoring
moment `C_m(alpha)`, `C_m(beta)`, and the apparent (added) mass of the air moved with the canopy.
The seven model factors `theta_1..theta_7` (`ps.ModelParams`) scale the drag, the moment and the
apparent-mass terms; their defaults give the nominal model.

**Frames.**
* Inertial frame: **NED** -- `X` north, `Y` east, `Z` **down**. Altitude above the datum is therefore
  `-Z`, and a descending parachute has `Zdot > 0`.
* Body frame (Fig. 2 of the paper): `z` along the symmetry axis from the canopy towards the payload,
  so in a steady vertical descent `w` is the descent rate and `theta = phi = 0`.
* Wind is given in NED as the velocity of the air mass (m/s toward north, east, down). The
  aerodynamics sees the air-relative velocity (Eqn 8).
"""),
    code(r"""
%matplotlib inline
import time

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

import parasim_jax as ps  # switches JAX to float64
from parasim_jax.report import (
    flight_condition_series, plot_flight_angles, plot_ground_track, plot_outputs, plot_states,
    plot_trajectory_3d,
)

print("parasim_jax", ps.__version__, "| JAX", jax.__version__, "| x64:", jax.config.jax_enable_x64)
"""),
    md(r"""
## The parachute

`ps.G12()` returns a `ParachuteSystem`: mass properties from a payload, canopy and lines on the
symmetry axis, geometry, and the `C_d*(alpha_T)`, `C_m*(alpha)` tables. Any field can be overridden,
e.g. `ps.G12(mass=900.0)`.
"""),
    code(r"""
system = ps.G12()
for name in ("mass", "Ixx", "Izz", "J1", "R_p", "l_SL", "S_ref", "c_ref"):
    print(f"{name:6s} = {float(getattr(system, name)):10.2f}")
"""),
    md(r"""
## The wind

The bundled `data/default_wind.csv` (made by `data/make_default_wind.py`, seeded) is a smooth wind
of a few m/s, like the paper's Figs 7-8. `load_wind_csv` validates the file and returns a
`ps.TimeTableWind` (a cubic spline in time, held at the end values outside the table).
"""),
    code(r"""
wind_file = ps.datasets.path("default_wind.csv")   # the bundled files, in a checkout or an install
wind = ps.load_wind_csv(wind_file)
t_fine = jnp.linspace(0.0, 150.0, 301)
w_fine = np.asarray(jax.vmap(lambda t: wind(t, jnp.zeros(3)))(t_fine))

fig = Figure(figsize=(8, 3.2))
ax = fig.add_subplot()
ax.plot(t_fine, w_fine[:, 0], label="wind_x (toward north)")
ax.plot(t_fine, w_fine[:, 1], label="wind_y (toward east)")
tx, ty = np.asarray(wind.table.x), np.asarray(wind.table.y)
ax.plot(tx, ty[:, 0], "k.", ms=3, label="table points")
ax.plot(tx, ty[:, 1], "k.", ms=3)
ax.set_xlabel("t [s]"); ax.set_ylabel("wind [m/s]"); ax.set_title(f"wind input: {wind_file.name}")
ax.grid(True, alpha=0.3); ax.legend(fontsize="small"); fig.tight_layout()
fig
"""),
    md(r"""
## Simulate a drop

Release at 1,000 m (`Z0 = -1000`), descending at 8.4 m/s with a small pitch of 0.05 rad, sampled at
10 Hz for 120 s. `ps.simulate` compiles on the first call (a few seconds) and then runs in
milliseconds. The model has no ground, so after landing the samples continue below altitude 0.
"""),
    code(r"""
#             u    v    w   p  q  r  phi theta psi X  Y  Z
y0 = jnp.array([0.0, 0.0, 8.4, 0, 0, 0, 0, 0.05, 0, 0, 0, -1000.0])
ts = jnp.linspace(0.0, 120.0, 1201)

t0 = time.perf_counter()
traj = ps.simulate(system, y0, ts, wind=wind)
traj.states.block_until_ready()
print(f"first call (compile + run): {time.perf_counter() - t0:.2f} s")

t0 = time.perf_counter()
traj = ps.simulate(system, y0, ts, wind=wind)
traj.states.block_until_ready()
print(f"second call (run only):     {1e3 * (time.perf_counter() - t0):.1f} ms")

print("status:", int(traj.status), "-", traj.message())
assert int(traj.status) == 0, traj.message()

altitude = -np.asarray(traj["Z"])
i = int(np.argmax(altitude <= 0)) if np.any(altitude <= 0) else None
if i:
    frac = altitude[i - 1] / (altitude[i - 1] - altitude[i])
    t_land = float(ts[i - 1] + frac * (ts[i] - ts[i - 1]))
    n, e = float(traj["X"][i]), float(traj["Y"][i])
    print(f"reaches altitude 0 at t = {t_land:.1f} s, {abs(n):.0f} m {'north' if n >= 0 else 'south'} and "
          f"{abs(e):.0f} m {'east' if e >= 0 else 'west'} of the release point")
print(f"descent rate Zdot: {float(traj['Zdot'][100]):.2f} m/s at t = 10 s, {float(traj['Zdot'][-1]):.2f} m/s at the end")
"""),
    md(r"""
### Trajectory and ground track

The ground track puts east (`Y`) on the horizontal axis and north (`X`) on the vertical one, like a
map; the orange arrows show the local wind (pointing downwind).
"""),
    code(r"""
plot_trajectory_3d(traj, title="G-12 drop: 3-D path")
"""),
    code(r"""
plot_ground_track(traj, wind, title="G-12 drop: ground track and wind")
"""),
    md(r"""
### States

All 12 states; angles in degrees and rates in deg/s. The release transient (the canopy swinging to
meet the air-relative velocity) is damped within about 20 s, after which the parachute drifts with
the wind.
"""),
    code(r"""
plot_states(traj, title="G-12 drop: the 12 states")
"""),
    md(r"""
### Flight conditions

Airspeed, total angle of attack `alpha_T`, `alpha`, `beta` (Eqns 9-11), altitude and ISA density.
The airspeed falls as the air gets denser near the ground.
"""),
    code(r"""
plot_flight_angles(traj, system, wind, title="G-12 drop: flight conditions")
"""),
    code(r"""
plot_outputs(traj, title="G-12 drop: positions and NED velocities")
"""),
    md(r"""
## Many drops at once: `vmap` over the drag scale

`ps.simulate` is a pure JAX function, so `jax.vmap` runs a batch of drops in one compiled call. Here
the drag factor `cd_scale` (`theta_2` of Eqn 16, `C_d = theta_1 + theta_2 C_d*`) takes 8 values.
Steady descent balances weight and drag, `m g = 1/2 rho V^2 S C_d`, so the descent rate should fall
roughly as `cd_scale^(-1/2)`. We average `Zdot` between 20 s and 60 s (after the release transient
and before any member lands).
"""),
    code(r"""
cd_scales = jnp.linspace(0.7, 1.4, 8)

def drop_batch(cd_scales):
    return jax.vmap(lambda c: ps.simulate(system, y0, ts, params=ps.ModelParams(cd_scale=c), wind=wind))(cd_scales)

t0 = time.perf_counter()
batch = drop_batch(cd_scales)
batch.states.block_until_ready()
print(f"8 drops (compile + run): {time.perf_counter() - t0:.2f} s")
print("statuses:", batch.message())
assert np.all(np.asarray(batch.status) == 0)

window = (np.asarray(ts) >= 20.0) & (np.asarray(ts) <= 60.0)
descent = np.asarray(batch.outputs["Zdot"])[:, window].mean(axis=1)
i1 = int(np.argmin(np.abs(np.asarray(cd_scales) - 1.0)))  # the nominal member
nominal = descent[i1] * np.sqrt(float(cd_scales[i1]))  # V * sqrt(cd_scale) is constant in steady descent
for c, v in zip(np.asarray(cd_scales), descent):
    print(f"cd_scale = {c:5.2f}: mean descent rate {v:6.3f} m/s")
"""),
    code(r"""
c = np.asarray(cd_scales)
c_fine = np.linspace(c.min(), c.max(), 100)
fig = Figure(figsize=(6.5, 4))
ax = fig.add_subplot()
ax.plot(c, descent, "o", label="simulated (mean Zdot, 20-60 s)")
ax.plot(c_fine, nominal / np.sqrt(c_fine), "--", label=r"$\propto$ cd_scale$^{-1/2}$ (steady drag balance)")
ax.set_xlabel("cd_scale (theta_2) [-]")
ax.set_ylabel("descent rate [m/s]")
ax.set_title("Descent rate vs drag scale (8 drops in one vmap)")
ax.grid(True, alpha=0.3); ax.legend(fontsize="small"); fig.tight_layout()
fig
"""),
    md(r"""
## Next steps

* `python -m parasim_jax.simulate_cli --help` runs the same drop from the command line and writes a run
  folder (`summary.json`, `trajectory.csv`, `figures/*.png`, `report.md`).
* Try another wind: `ps.ConstantWind((3.0, -2.0, 0.0))`, or `ps.AltitudeTableWind.from_table(...)`
  for a wind profile against altitude (`-Z`).
"""),
]

CHOOSE_AN_OPTIMISER = [
    md(r"""
# Which optimiser fits my flight test fastest? SPSA against exact gradients

The paper fits the 19 unknowns of Eqn 19 with SPSA because finite-difference gradients were too
expensive. parasim_jax's simulator is differentiable, so a gradient (reverse mode) or a residual
Jacobian (forward mode) costs a small, *measured* multiple of one simulation. For your data, run
the comparison from a terminal (about 25 minutes on 2 cores for all five methods and 40 starts;
`--methods spsa-calibrated,lm` for a quicker one):

```bash
python -m parasim_jax.compare --data my_flight.csv --output runs/my-compare
```

It writes `compare.json` (every number), `compare.md` (the table), `costs.csv` and
`figures/compare.png`. This notebook reads the run recorded in `benchmarks/results/`
(the bundled synthetic flight test) and shows how to read it.
"""),
    code(r"""
import json
from pathlib import Path
import matplotlib.pyplot as plt
import parasim_jax as ps
from parasim_jax.report import compare_table

record = json.loads(Path("../benchmarks/results/spsa_vs_autodiff.json").read_text())
summary = record["compare"]          # what `python -m parasim_jax.compare` writes as compare.json
print(compare_table(summary))
"""),
    md(r"""
**Reading the table.** *median final cost* and its quartiles are over the starts; *success* is the
fraction of starts within 1 % of the best cost any method found (a method that finds the optimum
only from lucky starts has a low success rate); *evals* counts each gradient or Jacobian as the
number of cost evaluations it takes to compute, measured at the start of the run; the wall time is
split into compile and run; the last columns give the time until the median start reaches SPSA's
median final cost and 1.1 x the best cost.
"""),
    code(r"""
eq = summary["simulation_equivalents"]
print(f"one gradient = {eq['grad_equivalents']:.1f} evaluations, one Jacobian = {eq['jac_equivalents']:.1f} "
      f"(batch of {eq['batch']})")
fig, ax = plt.subplots(figsize=(7, 4.5))
for name, m in summary["methods"].items():
    curve = m.get("median_curve")
    if curve:
        ax.plot(curve["time_s"], curve["cost"], label=m["label"])
if summary.get("noise_floor"):
    ax.axhline(summary["noise_floor"], color="grey", ls="--", label="noise floor")
ax.set(xscale="log", yscale="log", xlabel="steady wall time [s]", ylabel="median best cost so far")
ax.grid(True, which="both", alpha=0.3); ax.legend(fontsize=8)
fig
"""),
    md(r"""
**Picking.** Look at the cost against the time you wait: the method whose median curve drops first
and lowest, with a high success rate, is the one to use. On position and velocity data the residual
is small and nearly linear near the optimum, the case Levenberg-Marquardt is built for: it reaches
near the noise floor in a few tens of Jacobians, while SPSA needs thousands of evaluations and,
with the paper's gains, stalls far above it. SPSA remains the tool when the cost is not
differentiable or a derivative is too expensive. To use a method directly:

```python
data = ps.read_flight_data("my_flight.csv")
space = ps.paper_parameters({c: float(data.channels[c][0]) for c in ("X", "Y", "Z", "Xdot", "Ydot", "Zdot")})
cost = ps.make_pem_cost(data, space)
z0s = ps.estimate.initial_guesses(space, 40, jax.random.PRNGKey(0))      # (40, 19) in [0, 1]
res = ps.fit_multistart(ps.LeastSquaresFit(), cost.normalised_residuals, z0s)
theta = space.from_normalised(res.z)          # every start's best point, physical units
res.cost, res.messages()                      # its cost and why it stopped
```
"""),
]

FIND_THE_MISSING_EFFECT = [
    md(r"""
# Find the missing effect: diagnose, discover, add it, watch the error fall

A flight test that the parachute model does not fit. This notebook walks the whole loop on the
bundled dataset `data/hidden_effects/wind_shear.csv`: a synthetic G-12 drop whose truth hides a
physical effect the nominal model lacks (its truth file, kept apart, says which). We pretend not
to know it:

1. fit the nominal model and **compare** it with the measurements;
2. see **where and how it fails** (residual statistics, whiteness, cross-correlation);
3. check what the data can **identify** at all;
4. let the tool **rank the candidate effects** (score tests, refits, AIC/BIC, a library-free hint);
5. **add** the winner, refit, and watch the cost fall to the noise floor.

Everything below is one call, `ps.diagnose(data, add=[...])`, unpacked; the same runs from a shell
as `python -m parasim_jax.diagnose --data data/hidden_effects/wind_shear.csv --add wind_shear`.
"""),
    code(r"""
from pathlib import Path
import numpy as np
import matplotlib.pyplot as plt
import parasim_jax as ps
from parasim_jax import report as rep   # the diagnosis figures: rep.plot_residuals, ...

data = ps.read_flight_data(Path("..") / "data" / "hidden_effects" / "wind_shear.csv")
print(data.summary())
"""),
    md(r"""
## 1-4. Fit, test, rank

`diagnose` fits the nominal model (Levenberg-Marquardt from four starts), estimates the noise of
each channel from the residuals' differences, runs every test, score-tests all thirteen library
effects at "effect off", refits the top three by score and ranks them (`refit_all_significant=False`
keeps this notebook quick; the CLI's default also refits every other significant, distinguishable
candidate). About a minute on two CPU cores, half of it compiling. We let it add the effect it will find; in a real session you would read the
ranking first and then call `diagnose(..., add=[...])` (or `--add`) with your choice.
"""),
    code(r"""
diag = ps.diagnose(data, add=["wind_shear"], refit_all_significant=False, progress=False)
print(diag.verdict)
"""),
    md(r"""
### Where the nominal model fails

Residuals (measured − predicted) of the nominal model in red, with the ±2σ noise band; blue is the
model with the effect added. The horizontal positions drift away by tens of metres, far outside the
noise, and the residual autocorrelation is far outside the 99 % band of a white residual.
"""),
    code(r"""
rep.plot_residuals(diag); plt.show()
rep.plot_whiteness(diag); plt.show()
"""),
    code(r"""
for c, s in diag.nominal.residuals.stats.items():
    print(f"{c:5s} RMSE {s.rmse:8.3f}  bias {s.bias:+8.3f}  fit {s.fit_percent:6.2f} %  Theil {s.theil:.3g}  "
          f"Ljung-Box p {s.whiteness_p:.2g}")
rep.plot_xcorr(diag); plt.show()
"""),
    md(r"""
### What the data can identify

The Fisher information from the autodiff Jacobian gives Cramér–Rao and coloured-residual (HAC)
standard errors. As the paper found, with positions and velocities only the C_m scale and the
apparent-mass scales are not identifiable (SE ≥ 10 % of their box), and the C_d offset and scale
are strongly correlated: the data see the drag at the flight's angle of attack, not its two parts.
"""),
    code(r"""
idf = diag.identifiability
print(idf.summary(["cd_offset", "cd_scale", "cm_scale", "a11_scale", "a33_scale", "X0", "Z0", "w0"]))
print("strongest correlations:", idf.strongest_correlations(3))
rep.plot_identifiability(diag); plt.show()
"""),
    md(r"""
### The ranking

Each candidate's score statistic (no refit), and for the refitted ones the likelihood ratio,
AIC and BIC against the equally polished nominal model. `distinguishability` is the share of an
effect's sensitivity the base parameters cannot mimic: an updraft or a density factor is almost
entirely mimicked by the drag coefficient in a steady descent, so no position/velocity data can
single them out.
"""),
    code(r"""
print(f"{'effect':15s} {'score':>9s} {'dof':>3s} {'distinct':>8s} {'dAIC':>10s}  estimates")
for k in diag.ranking:
    r = diag.candidates[k]
    daic = f"{r.refit.aic - diag.nominal.aic:+10.1f}" if r.refit else " " * 10
    est = ", ".join(f"{n}={v[0]:.3g}±{v[2]:.2g}" for n, v in (r.estimates or {}).items())
    print(f"{k:15s} {r.score:9.1f} {r.score_dof:3d} {r.distinguishability:8.2f} {daic}  {est}")
rep.plot_ranking(diag); plt.show()
"""),
    md(r"""
### A hint that does not depend on the library

The equation-error force: measured acceleration minus the model's acceleration at the *measured*
motion, regressed on candidate features by sequentially thresholded least squares. It points at a
horizontal force that changes over the flight, and converts the mean force into an equivalent wind
error.
"""),
    code(r"""
print("\n".join(diag.hint.sentences()))
print("equivalent wind error (north, east) [m/s]:", np.round(diag.hint.equivalent_wind, 2))
rep.plot_hint(diag); plt.show()
"""),
    md(r"""
## 5. Add the effect and watch the error fall

The cost ladder: the nominal model, then with the wind shear. The residuals become white and the
cost falls to the noise floor, the expected cost of the true model under the measurement noise.
Finally the truth file, opened only now.
"""),
    code(r"""
rep.plot_ladder(diag); plt.show()
truth = ps.read_truth(Path("..") / "data" / "hidden_effects" / "wind_shear.truth.json")
check = rep.truth_check(diag, truth)
print("hidden:", truth["hidden_effect"])
print(f"nominal cost / noise floor: {check['nominal_cost_over_floor']:.2f}")
print(f"with wind_shear:            {check['wind_shear_cost_over_floor']:.3f}")
for n, e in check["estimates"].items():
    print(f"{n}: {e['estimate']:.4f} (truth {e['truth']:.4f}, {e['error_in_se']:+.1f} SE)")
# the checks the test suite makes of this scenario (tests/test_diagnose.py makes them of the others)
assert not diag.nominal.residuals.passes
assert check["found_hidden"] and diag.ladder[-1].residuals.passes
assert check["wind_shear_cost_over_floor"] <= 1.10
assert all(abs(e["error_in_se"]) <= 3 for e in check["estimates"].values())
"""),
    md(r"""
**Your own effect.** Anything the library lacks is a small `ps.AbstractEffect` subclass with its
parameters as fields and a `parameters` table of units and bounds; pass it in the candidates,
`ps.diagnose(data, {"mine": Mine(), **ps.effect_library()})`, and the loop is the same. The README
has a worked example (a canopy that disreefs mid-flight).
"""),
]

REAL_FLIGHT_LOG = [
    md(r"""
# From a real flight log to a drag coefficient and a diagnosis

This notebook takes a **real** logger file, nothing made by our model: the AltOS TeleMetrum export of
the Western Engineering Rocketry Team's *Prometheus* flight at Spaceport America Cup on 24 June 2022
(from RocketPy's repository, MIT licence; the trimmed excerpt and its licence are in `data/logs/`).
The rocket (about 16.9 kg after burnout) came down under a 24 in drogue from apogee, then under a
72 in main (vendor C_d 2.2) from about 457 m above the ground, with the drogue and the body still
attached. There is no wind record.

The steps: **ingest** the log (site, the day's atmosphere, events, the main-canopy window), **check**
that the data can be our system, **fit** the effective drag coefficient with its standard error,
and **look at what the model misses**.
"""),
    code(r"""
%matplotlib inline
import numpy as np
import parasim_jax as ps

LOG = "../data/logs/prometheus_2022_telemetrum.csv"
SYSTEM = "../data/logs/prometheus_2022_system.json"
ing = ps.ingest_log(LOG)            # = python -m parasim_jax.ingest LOG --output DIR
data, report = ing.flight, ing.report
print(data)
for r in report["removed"]:
    print(f"removed {r['count']:5d} {r['what']}: {r['reason']}")
ev = report["events"]
print({k: v for k, v in ev["detected"].items()})
print("logger's own states:", [(s["state"], s["t"]) for s in ev["logger_states"]])
"""),
    code(r"""
ing.figure()
"""),
    md(r"""
**The day's atmosphere.** The pad is 1,390 m above sea level (GPS) and it was a hot June afternoon:
the ground temperature is fitted so that the barometric heights agree with the GPS heights (the
logger's own standard atmosphere under-reads heights on a hot day). The density at the site is then
several per cent below the ISA's there and about 20 % below sea level's: a fit in sea-level air
gets the drag coefficient wrong by that much.
"""),
    code(r"""
atm = report["atmosphere"]
print(f"site {atm['elevation_m']:.0f} m, ground {atm['pressure_Pa']:.0f} Pa, "
      f"{atm['temperature_C']:.1f} +- {atm['temperature_se_C']:.1f} deg C ({atm['temperature_from']})")
print(f"density at the site {atm['density_at_site_kg_m3']:.3f} kg/m^3; ISA there {atm['isa_density_at_site_kg_m3']:.3f}; "
      f"sea level 1.225")
top = float(np.max(ing.height[1]))
print(f"apogee {top:.0f} m above the pad; the logger's standard atmosphere says "
      f"{atm['logger_standard_atmosphere']['apogee_height_m']:.0f} m")
"""),
    md(r"""
**Is this the system?** The model needs the user's own parachute. A G-12 cargo parachute (1,060 kg)
would fall much faster in this air; the rocket described in `prometheus_2022_system.json` falls about
as fast as measured. `ps.check_system` says so before any fitting (and `fit_descent` warns).
"""),
    code(r"""
system = ps.read_system(SYSTEM)
print(ps.check_system(data, ps.G12(), ing.atmosphere)["message"])
print(ps.check_system(data, system, ing.atmosphere)["message"])
"""),
    md(r"""
**The fit.** `ps.fit_descent` estimates C_d,eff (as a scale on the system's C_d), the initial velocity
and position and a constant wind, with each channel weighted by its own measured noise (so nothing
depends on where the origin is) and each channel used only where it was sampled (baro height at
10 Hz, GPS at 1 Hz). Every estimate carries a standard error, inflated for coloured residuals
(Newey-West); estimates on a bound of their box are flagged. This takes a minute or two (the
compilation of the simulator and its exact Jacobians dominates).
"""),
    code(r"""
fit = ps.fit_descent(data, system, ing.atmosphere)
print(fit.summary())
"""),
    code(r"""
fit.figure()
"""),
    md(r"""
**Reading it.** C_d,eff comes out near 2.7, above the vendor's 2.2 for the main alone: the drogue and
the rocket body still hang in the flow and add drag (an independent estimate with the site's density
gives about 2.7 too). In sea-level air the same descent would have needed a C_d lower by the density
ratio, which happens to land near the vendor's number: a fit in the wrong air looks right for the
wrong reason.

The cost is tens of times the noise floor: the model does not explain the data to the noise. The
residuals are not noise either: the GPS positions and velocities swing with periods of 12-26 s and
amplitudes of metres per second. The descent fit's model has no periodic motion, and the fit says so
plainly instead of naming an unrelated effect; the diagnosis below tries the library's circling canopy
(`Coning`). Because the residuals are coloured, the white-noise standard errors are several times too
small; the inflated ones are what to quote.
"""),
    code(r"""
rho_day = float(ing.atmosphere.density(ing.atmosphere.altitude(float(np.median(data.channels["Z"][data.mask("Z")])))))
print(f"C_d,eff = {fit.cd_eff:.3f} +- {fit.cd_eff_se:.3f}; in sea-level air the same descent gives "
      f"{fit.cd_eff * rho_day / 1.225:.2f} (density ratio {rho_day / 1.225:.3f})")
for line in fit.periodic_findings():
    print("-", line)
# what this notebook claims, checked (the test suite executes it)
assert 2.5 < fit.cd_eff < 2.9 and fit.cd_eff_se < 0.1
assert fit.cost_ratio > 5                            # the model misses something ...
assert any(f.startswith(("Xdot", "Ydot")) for f in fit.periodic_findings())   # ... periodic, in the GPS velocities
assert fit.check["plausible"]                        # the system can be this flight
"""),
    md(r"""
**The diagnosis.** `ps.diagnose` starts from the paper's model in still air (the log has no wind
record), tests every effect of the library against the residuals, refits the promising ones and
says in plain words what is missing, then looks at what the best model still leaves. Here it refits
only the two best-scored candidates (a minute or two): expect a wind first (the still-air model lacks
it; `wind_bias` is a constant wind), then the periodic motion that remains, with its periods. The
CLI's default refits every significant candidate (about two minutes more): on this log it then
adds `Coning` at the 25.5 s period (a circling canopy, chi2 down by a third) and an updraft layer
near the ground, and what is left are loops of 12-13 s that nothing in the library has.
"""),
    code(r"""
# = python -m parasim_jax.diagnose --data ... --system ... --top 2 --only-top (refit the two best-scored candidates)
diag = ps.diagnose(data, system=system, top=2, refit_all_significant=False, progress=False)
print(diag.verdict)
print(diag.effective_cd())
assert diag.found and diag.found[0] == "wind_bias"          # the still-air model lacks the wind
assert any(pk and pk["significant"] for pk in diag.periodic.values())   # and what remains is periodic
assert "oscillate" in diag.verdict and "AbstractEffect" in diag.verdict
"""),
]

NOTEBOOKS = {"simulate_g12_drop.ipynb": SIMULATE_G12_DROP, "choose_an_optimiser.ipynb": CHOOSE_AN_OPTIMISER,
             "find_the_missing_effect.ipynb": FIND_THE_MISSING_EFFECT, "real_flight_log.ipynb": REAL_FLIGHT_LOG}


def main() -> None:
    for name, cells in NOTEBOOKS.items():
        nb = new_notebook(cells=cells, metadata={"kernelspec": KERNELSPEC, "language_info": {"name": "python"}})
        nbformat.validate(nb)
        path = HERE / name
        nbformat.write(nb, path)
        print(f"wrote {path} ({len(cells)} cells, no outputs)")


if __name__ == "__main__":
    main()
