"""Parameter estimation: constrained SPSA (more modules to come)."""

from ._spsa import (
    AbstractPerturbation as AbstractPerturbation,
    GainSchedule as GainSchedule,
    Rademacher as Rademacher,
    SPSA as SPSA,
    SPSAHistory as SPSAHistory,
    SPSAResult as SPSAResult,
    SPSAState as SPSAState,
    minimize as minimize,
    multistart as multistart,
)
