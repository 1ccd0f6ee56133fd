"""dexjax.evaluate: the closed loop of Algorithm 1 (rollout.py), episode rows and their
aggregates (metrics.py), and the MJX / C MuJoCo glue (backends.py)."""

from dexjax.evaluate.backends import (
    EpochEvaluator,
    EvalConfig,
    env_config_for,
    evaluate_c,
    evaluate_mjx,
    evaluate_policy,
    make_mjx_episodes,
    make_plan_fn,
    run_evaluation,
)
from dexjax.evaluate.metrics import (
    aggregate,
    episode_rows,
    format_table,
)
from dexjax.evaluate.rollout import RolloutCarry, Trace, rollout, rollout_python

__all__ = [
    "EpochEvaluator",
    "EvalConfig",
    "RolloutCarry",
    "Trace",
    "aggregate",
    "env_config_for",
    "episode_rows",
    "evaluate_c",
    "evaluate_mjx",
    "evaluate_policy",
    "format_table",
    "make_mjx_episodes",
    "make_plan_fn",
    "rollout",
    "rollout_python",
    "run_evaluation",
]
