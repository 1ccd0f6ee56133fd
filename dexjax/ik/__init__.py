"""dexjax.ik: a generic batched box-constrained Levenberg-Marquardt solver (see dexjax.ik.lm)."""

from dexjax.ik.lm import (
    LMConfig,
    LMResult,
    LMState,
    box_starts,
    lm_propose,
    lm_running,
    lm_start,
    lm_update,
    projected_gradient,
    solve,
    solve_multistart,
    spd_solve,
    value_and_jacfwd,
)

__all__ = [
    "LMConfig",
    "LMResult",
    "LMState",
    "lm_propose",
    "lm_running",
    "lm_start",
    "lm_update",
    "box_starts",
    "projected_gradient",
    "solve",
    "solve_multistart",
    "spd_solve",
    "value_and_jacfwd",
]
