"""parasim_jax: parachute flight dynamics and parameter estimation in JAX.

The simulator implements the NPS 6-DOF G-12 model of Kothandaraman & Rotea (J. Aircraft
42(5), 2005), Eqns 1-18. Double precision is switched on at import (ODE solutions and
finite-difference-like optimisers need it); set ``PARASIM_JAX_X64=0`` before importing to
keep JAX's default single precision. On CPU it also asks XLA for one host device per core
(``PARASIM_JAX_CPU_DEVICES=1`` to opt out) so that :func:`batch_vmap` can use every core, and
for XLA's classic CPU kernel emitters, which compile this model's programs about a third
faster at the same run time (``PARASIM_JAX_CPU_FAST_COMPILE=0`` to opt out), and for
while loops compiled into one function each, which runs the solver's steps 2-4x faster
(``PARASIM_JAX_CPU_FUSED_LOOPS=0`` to opt out; see :func:`_xla_flags`). These only take
effect if set before JAX's CPU backend starts, and none overrides a flag already in
``XLA_FLAGS``.

It also sets the BLAS under JAX's CPU linear algebra (SciPy's OpenBLAS) to one thread, whose
idle workers otherwise spin on the cores XLA computes on (``PARASIM_JAX_BLAS_THREADS=0`` to opt
out; see :mod:`parasim_jax._blas`).

Importing parasim_jax also switches on JAX's persistent compilation cache, in
``$XDG_CACHE_HOME/parasim_jax/jax/<machine>`` (``~/.cache/...`` by default), so that a second
run loads its compiled programs instead of compiling them again; ``PARASIM_JAX_CACHE=0``
before importing opts out, ``PARASIM_JAX_CACHE=/a/folder`` picks the folder, and a cache
set up for JAX by the user is left alone (see :mod:`parasim_jax._cache`).
"""

import os as _os


# jaxlib releases whose XLA knows --xla_cpu_use_fusion_emitters (an unknown flag aborts the
# process when the backend starts, so it is only passed to releases it was tested with).
_FAST_COMPILE_JAXLIB = ("0.10.",)
# XLA:CPU compiles a while loop into one function when it touches fewer bytes than this
# (XLA's default: 1 kB); parasim_jax raises it so that the solver's loops qualify.
_LOOP_KEY = "xla_cpu_small_while_loop_byte_threshold"
_LOOP_BYTES = 1_000_000_000


def _xla_flags(flags: str, environ, cpu_count: int, jaxlib_version: str) -> str:
    """``XLA_FLAGS`` with parasim_jax's CPU settings added (a pure function, for testing).

    * ``--xla_force_host_platform_device_count=N`` (N = ``PARASIM_JAX_CPU_DEVICES``, default
      the core count): one XLA host device per core, used by :func:`batch_vmap`.
    * ``--xla_cpu_use_fusion_emitters=false`` (unless ``PARASIM_JAX_CPU_FAST_COMPILE=0``, and
      only for the jaxlib releases in ``_FAST_COMPILE_JAXLIB``): XLA's classic CPU emitters.
      The study's programs are a few hundred small kernels, each compiled as its own LLVM
      module by the newer emitters; the classic ones compile them in about 0.65x the time
      and run them as fast (``benchmarks/bench_study.py`` runs the study both ways:
      ``benchmarks/results/study.md``). Results agree with the other emitters to ~1e-9 relative.

    * ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000``
      (unless ``PARASIM_JAX_CPU_FUSED_LOOPS=0``; same releases): XLA:CPU compiles a while loop
      that calls no library routine (no LAPACK, no host callback) into one function instead
      of running its body as a few hundred separately dispatched kernels per iteration. Its
      default does this only for loops that touch under 1 kB; the solver's loops touch more.
      On the project's machine one 120 s trajectory ran about 5x faster (3.7 to 0.7-0.8 ms)
      and the paper's study about 2x warm (``benchmarks/results/numba_reference.md``, ``study.md``); results agree with the
      kernel-by-kernel execution to rounding (states ~1e-15, sensitivities ~1e-13 relative). An ``xla_backend_extra_options`` already in
      ``XLA_FLAGS`` gets the key appended unless it sets it.

    A flag the user already put in ``XLA_FLAGS`` is left as it is.
    """
    out = flags.split()
    if "xla_force_host_platform_device_count" not in flags:
        n = int(environ.get("PARASIM_JAX_CPU_DEVICES", cpu_count or 1))
        if n > 1:
            out.append(f"--xla_force_host_platform_device_count={n}")
    fast = environ.get("PARASIM_JAX_CPU_FAST_COMPILE", "1") != "0"
    if fast and "xla_cpu_use_fusion_emitters" not in flags and jaxlib_version.startswith(_FAST_COMPILE_JAXLIB):
        out.append("--xla_cpu_use_fusion_emitters=false")
    fused = environ.get("PARASIM_JAX_CPU_FUSED_LOOPS", "1") != "0"
    if fused and _LOOP_KEY not in flags and jaxlib_version.startswith(_FAST_COMPILE_JAXLIB):
        opt = "--xla_backend_extra_options="
        for i, flag in enumerate(out):
            if flag.startswith(opt):  # the user's backend options: add ours to them
                out[i] = f"{flag},{_LOOP_KEY}={_LOOP_BYTES}" if flag != opt else f"{opt}{_LOOP_KEY}={_LOOP_BYTES}"
                break
        else:
            out.append(f"{opt}{_LOOP_KEY}={_LOOP_BYTES}")
    return " ".join(out)


def _set_xla_flags():
    from importlib import metadata

    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:  # pragma: no cover - jax needs jaxlib
        version = ""
    flags = _os.environ.get("XLA_FLAGS", "")
    new = _xla_flags(flags, _os.environ, _os.cpu_count() or 1, version)
    if new != flags:
        _os.environ["XLA_FLAGS"] = new


_set_xla_flags()

import jax as _jax  # noqa: E402

if _os.environ.get("PARASIM_JAX_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from . import _cache  # noqa: E402

_cache.configure()

from . import _blas  # noqa: E402

_blas.configure()

from ._interrupt import Interrupted as Interrupted
from ._parallel import batch_vmap as batch_vmap
from ._simulate import (
    OUTPUT_NAMES as OUTPUT_NAMES,
    OUTPUT_UNITS as OUTPUT_UNITS,
    STATUS_MESSAGES as STATUS_MESSAGES,
    Trajectory as Trajectory,
    output_channels as output_channels,
    simulate as simulate,
)
from .model._aero import (
    FlightConditions as FlightConditions,
    aero_forces_moments as aero_forces_moments,
    drag_coefficient as drag_coefficient,
    flight_angles as flight_angles,
)
from .model._atmosphere import AbstractAtmosphere as AbstractAtmosphere, ConstantDensity as ConstantDensity, ISA as ISA
from .model._atmosphere import (
    SiteAtmosphere as SiteAtmosphere,
    SoundingAtmosphere as SoundingAtmosphere,
    isa_pressure as isa_pressure,
)
from .model._dynamics import (
    STATE_NAMES as STATE_NAMES,
    STATE_UNITS as STATE_UNITS,
    apparent_mass as apparent_mass,
    body_to_ned as body_to_ned,
    flight_conditions as flight_conditions,
    forces_moments as forces_moments,
    mass_matrix_margin as mass_matrix_margin,
    vector_field as vector_field,
)
from .model._effects import AbstractEffect as AbstractEffect
from .model._library import (
    EFFECT_CLASSES as EFFECT_CLASSES,
    EFFECT_LIBRARY as EFFECT_LIBRARY,
    AntennaOffset as AntennaOffset,
    Breathing as Breathing,
    Coning as Coning,
    DensityFactor as DensityFactor,
    Glide as Glide,
    MeasurementLag as MeasurementLag,
    ReynoldsDrag as ReynoldsDrag,
    Updraft as Updraft,
    UpdraftLayer as UpdraftLayer,
    WindBias as WindBias,
    WindScale as WindScale,
    WindShear as WindShear,
    WindProfile as WindProfile,
    YawTorque as YawTorque,
    effect_library as effect_library,
)
from .model._system import (
    G12 as G12,
    ModelParams as ModelParams,
    ParachuteSystem as ParachuteSystem,
    rigid_body_from_components as rigid_body_from_components,
    expected_descent_rate as expected_descent_rate,
    system_from_spec as system_from_spec,
)
from .model._spec import (
    read_atmosphere as read_atmosphere,
    read_sounding as read_sounding,
    read_system as read_system,
    atmosphere_from_dict as atmosphere_from_dict,
    data_atmosphere as data_atmosphere,
)
from .model._table import Table1D as Table1D
from .model._wind import (
    AbstractWind as AbstractWind,
    AltitudeTableWind as AltitudeTableWind,
    ConstantWind as ConstantWind,
    TimeTableWind as TimeTableWind,
)

from .data import (
    PAPER_CHANNELS as PAPER_CHANNELS,
    FlightData as FlightData,
    GPSNoise as GPSNoise,
    check_plausibility as check_plausibility,
    mask_spikes as mask_spikes,
    load_wind_csv as load_wind_csv,
    make_synthetic_flight as make_synthetic_flight,
    make_synthetic_campaign as make_synthetic_campaign,
    noise_floor as noise_floor,
    read_flight_data as read_flight_data,
    read_truth as read_truth,
    true_params as true_params,
    true_effects as true_effects,
    true_y0 as true_y0,
    write_flight_data as write_flight_data,
    write_truth as write_truth,
)
from .estimate import (
    PAPER_BOUNDS as PAPER_BOUNDS,
    SPSA as SPSA,
    Blocking as Blocking,
    CurvatureScaling as CurvatureScaling,
    GainCalibration as GainCalibration,
    GainSchedule as GainSchedule,
    TailAveraging as TailAveraging,
    Parameter as Parameter,
    ParameterSpace as ParameterSpace,
    effect_parameters as effect_parameters,
    PEMCost as PEMCost,
    SPSAResult as SPSAResult,
    StudyConfig as StudyConfig,
    StudyResult as StudyResult,
    find_outliers as find_outliers,
    make_pem_cost as make_pem_cost,
    minimize as minimize,
    multistart as multistart,
    paper_parameters as paper_parameters,
    polish_study as polish_study,
    run_study as run_study,
    ProjectedAdam as ProjectedAdam,
    BoundedLBFGS as BoundedLBFGS,
    LeastSquaresFit as LeastSquaresFit,
    FitResult as FitResult,
    fit as fit,
    fit_multistart as fit_multistart,
    LOSSES as LOSSES,
    active_mask as active_mask,
    robust_cost as robust_cost,
    CompareConfig as CompareConfig,
    Campaign as Campaign,
    CampaignResult as CampaignResult,
    fit_campaign as fit_campaign,
    make_campaign as make_campaign,
    compare_methods as compare_methods,
)

from .estimate._descent import (
    DescentFit as DescentFit,
    SystemMismatchWarning as SystemMismatchWarning,
    check_system as check_system,
    fit_descent as fit_descent,
)
from .estimate._uncertainty import Uncertainty as Uncertainty, effective_cd as effective_cd, parameter_uncertainty as parameter_uncertainty
from .logs import IngestOptions as IngestOptions, Ingested as Ingested, read_log as read_log
from .logs import ingest as ingest_log, write_ingest as write_ingest  # noqa: F401 (public: ps.ingest_log)

from .diagnose import (
    AirProfile as AirProfile,
    CandidateModels as CandidateModels,
    Diagnosis as Diagnosis,
    ForceProfile as ForceProfile,
    Localisation as Localisation,
    air_profile as air_profile,
    force_profile as force_profile,
    analyse_residuals as analyse_residuals,
    diagnose as diagnose,
    localise as localise,
)

from . import datasets as datasets  # the bundled data files: ps.datasets.path("synthetic_g12.csv")

from ._version import __version__ as __version__
