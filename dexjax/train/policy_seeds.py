"""The seed axis of ``dexjax.train.policy_loop.fit_seeds``: states stacked over seeds, the
jitted (vmapped) epochs on them, resuming every seed from its checkpoints, and the rows of a
stacked evaluation. Shape letters: S seeds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from dexjax.train.checkpoint import Checkpointer
from dexjax.train.policy_checkpoint import TrainedPolicy, restore_state


def stack(trees: Sequence[Any]) -> Any:
    """Pytrees of the seeds -> one pytree, each leaf stacked on a leading seed axis [S, ...]."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def unstack(tree: Any, i: int) -> Any:
    """Seed ``i``'s slice of a stacked pytree."""
    return jax.tree.map(lambda x: x[i], tree)


def stacked_epochs(epochs: Callable, num_seeds: int) -> Callable:
    """``epochs`` (make_epochs') on states stacked over ``num_seeds`` seeds, jitted:
    (states, data, run_keys [S, 2], length) -> (states, losses [S, length]). One seed runs
    ``epochs`` itself on the seed's state: the program of a one-seed run (the quickstart) is
    then the one it was before seeds were stacked, and so are its numbers (a vmap of one turns
    the matmuls into batched ones, whose float rounding differs: the quickstart's direct policy
    then ended 4.8 / 5.3 cm from the goal instead of 4.7 / 5.2)."""
    if num_seeds > 1:
        return jax.jit(jax.vmap(epochs, in_axes=(0, None, 0, None)), static_argnums=3)
    one = jax.jit(epochs, static_argnums=3)

    def run(states, data, run_keys, length):
        state, losses = one(unstack(states, 0), data, run_keys[0], length)
        return jax.tree.map(lambda x: x[None], (state, losses))

    return run


def resume_seeds(ckpt_dirs, cfgs, fresh, log):
    """The stacked states, losses and evals to resume ``fit_seeds`` from: every seed at the
    latest epoch all of them have a checkpoint of (a run stopped while it saved the seeds one
    after the other leaves some one checkpoint ahead); (fresh, [], []) without checkpoints."""
    latest = [Checkpointer(d).latest_step() if d is not None else None for d in ckpt_dirs]
    if all(e is None for e in latest):
        return fresh, [[] for _ in cfgs], [[] for _ in cfgs]
    if any(e is None for e in latest):
        raise ValueError(f"checkpoints {dict(zip(map(str, ckpt_dirs), latest))}: some seeds of "
                         "this run have checkpoints and some none; expected all or none (move "
                         "the folders without one away, or train those seeds apart)")
    epoch = min(latest)
    parts = [restore_state(d, c, unstack(fresh, i), epoch)
             for i, (d, c) in enumerate(zip(ckpt_dirs, cfgs))]
    if log:
        log(f"resumed {len(cfgs)} seed(s) from their checkpoints at epoch {epoch}")
    return stack([p[0] for p in parts]), [p[1] for p in parts], [p[2] for p in parts]


def stacked_rows(eval_stacked: Callable, policy: TrainedPolicy, epoch: int,
                 num_seeds: int) -> list[dict]:
    """``fit_seeds``' eval_stacked(policy, epoch): its rows, one per seed, checked."""
    rows = list(eval_stacked(policy, epoch))
    if len(rows) != num_seeds:
        raise ValueError(f"eval_stacked returned {len(rows)} rows at epoch {epoch} for "
                         f"{num_seeds} seeds; expected one per seed")
    return rows
