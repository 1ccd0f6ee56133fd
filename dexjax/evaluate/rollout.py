"""The closed loop of Algorithm 1 (Liconti et al. 2024), generic over the environment.

Shape letters: L past states, N chunk length, H actions executed per plan, T steps per episode,
A = 25 action dims.

Algorithm 1, as implemented here (the index convention of dexjax.models.policy and
dexjax.train.policy_data, so training and inference agree):

    reset; sense (s_0, o_0); buffer = [s_0] * L (padding flagged), count = 1
    repeat ceil(T / H) times:                        # one plan
        tau = plan(buffer, o, pad)                   # [N, A] = decoder(pi(buffer, o)) or pi(...)
        for k = 1 .. H:                              # the paper's tau[L-n+k], 1-based
            a = tau[L - n + k - 1]                   # 0-based; execute_slice(cfg)
            (blend "crossfade": a = the cross-fade from the previous plan's chunk to tau over
             its first frames; dexjax.evaluate.rollout.executed_actions)
            env = step(env, a); sense (s, o)         # s := a in real-robot mode
            buffer = buffer[1:] + [s]; count = min(count + 1, L)
    (steps past T are not executed)

The buffer holds the latest L sensed states, oldest first; ``pad[i]`` is True for the L - count
leading entries that still repeat s_0. The chunk's entry tau[j] stands for the action of frame
t-L+n+j (t the latest sensed frame, sensed before its action), so tau[L-n+k-1] is the action of
frame t+k-1: the plan at frame t executes the actions of frames t .. t+H-1, as the demos' windows
in dexjax.train.policy_data pair them. H < n + N - L (PolicyConfig) keeps every executed index inside
the chunk.

Two implementations with the same semantics:
- ``rollout``: pure JAX (lax.scan over plans, an inner lax.scan over the H steps), for one
  episode; jit and vmap it over episodes (MJX).
- ``rollout_python``: a plain Python loop over a stateful env with ``step(a)`` / ``observe()``
  (C MuJoCo's CEnv), numpy in and out.

The environment enters as functions: step_fn(env_state, action [A]) -> env_state and
observe_fn(env_state) -> (robot_state [A], object_pose [7]) (noisy, as the env decides). The
policy enters as plan_fn(buffer [L, A], object_pose [7], pad [L] bool) -> tau [N, A], physical
units (``dexjax.evaluate.make_plan_fn`` builds it from a trained policy).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax import schema as S
from dexjax.models.policy import PolicyConfig, execute_slice
from dexjax.spaces import WRIST_POS, plan_states

PlanFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


@struct.dataclass
class RolloutCarry:
    """The loop's state. env: the env state; buffer: [L, A] latest sensed states, oldest first;
    commanded: [L, A] the action in force at each of them (the sensed state after reset for
    the first); count: int32 [] real states in the buffer (<= L); object_pose: [7] latest
    sensed; t: int32 [] steps executed; previous: [N, A] the last plan's chunk (zeros before
    the first plan)."""

    env: Any
    buffer: jax.Array
    commanded: jax.Array
    count: jax.Array
    object_pose: jax.Array
    t: jax.Array
    previous: jax.Array


@struct.dataclass
class Trace:
    """What happened, step by step (only when ``record``): actions [T, A] executed, states [T, A]
    put into the buffer after each step, plans [P, N, A] every chunk planned (P = ceil(T / H))."""

    actions: jax.Array
    states: jax.Array
    plans: jax.Array


BLENDS = ("none", "crossfade")
DEFAULT_BLEND = "crossfade"
"""The execution of the evaluation, the decoder's cover replay and deployment (EvalConfig.blend
gives the measurements behind it)."""
"""How a plan's executed actions meet the previous plan's (``executed_actions``): "none" is
Algorithm 1 (the paper); "crossfade" ramps from the previous plan's continuation to the new one."""


def check_blend(blend: str, where: str) -> None:
    """ValueError naming ``where`` unless ``blend`` is one of BLENDS."""
    if blend not in BLENDS:
        raise ValueError(f"{where} is {blend!r}; expected one of {BLENDS}")


def blend_frames(cfg: PolicyConfig) -> int:
    """B: the executed frames of a plan that the previous plan's chunk also covers,
    min(H, n + N - L - H) (>= 1 by PolicyConfig's H < n + N - L). The plan made H frames earlier
    holds the actions of frames t .. t + B - 1 at its indices L - n + H .. L - n + H + B - 1."""
    return min(cfg.execute, cfg.chunk_len - cfg.execute_start - cfg.execute)


def executed_actions(cfg: PolicyConfig, tau, previous, has_previous, blend: str = "none"):
    """The H actions a plan executes: tau[execute_slice(cfg)], or with ``blend="crossfade"`` a
    linear cross-fade over its first B = ``blend_frames(cfg)`` frames from ``previous`` (the chunk
    planned H frames earlier, which predicts the same frames) to ``tau``: action k (1-based) is
    w_k tau_k + (1 - w_k) previous_k with w_k = k / (B + 1) for k <= B, tau_k after.

    Why: consecutive plans disagree. Executing each new chunk at once moved the commanded wrist by
    a median 24-36 mm at plan boundaries (p95 up to 128 mm, up to 4 m/s at 30 Hz) against 1-2 mm
    inside a plan (both heads, the default quickstart, session 6); the cross-fade spreads that
    disagreement over B frames, as ACT's temporal ensembling averages the chunks that predict a
    frame, while keeping Algorithm 1's plan every H frames. The 25-D actions blend linearly: hand
    joints and wrist position as they are, the wrist's 6-D rotation column-wise (a continuous
    representation; the env orthonormalises it, dexjax.spaces.rot6d_to_matrix), which for the
    small angles between consecutive plans is the interpolated rotation.

    numpy or JAX arrays alike (jit-safe: no branching on values).

    Args:
        cfg: the policy config (L, n, N, H).
        tau: [N, A] (or [B_env, N, A]) the new chunk, world actions.
        previous: same shape: the previous plan's chunk (ignored where has_previous is False).
        has_previous: bool array [] (or [B_env]): whether there was a previous plan.
        blend: one of BLENDS.

    Returns:
        [H, A] (or [B_env, H, A]) the actions to execute.
    """
    check_blend(blend, "blend")
    sl = execute_slice(cfg)
    new = tau[..., sl, :]
    if blend == "none":
        return new
    b = blend_frames(cfg)
    k = np.arange(1, cfg.execute + 1)
    weight = np.where(k <= b, k / (b + 1), 1.0)  # [H] on the new chunk
    later = np.minimum(cfg.execute_start + cfg.execute + k - 1, cfg.chunk_len - 1)
    continuation = previous[..., later, :]  # [.., H, A]; rows k > B get weight 0
    old_weight = (1.0 - weight) * has_previous[..., None]  # [.., H]: 0 for a first plan
    return (1.0 - old_weight[..., None]) * new + old_weight[..., None] * continuation


def command_steps(cfg: PolicyConfig, actions) -> dict:
    """How far the commanded wrist moves per step, at plan boundaries and inside plans.

    Args:
        cfg: the policy config (H, actions per plan).
        actions: [..., T, A] executed actions (world), numpy or JAX.

    Returns:
        {dexjax.schema.BOUNDARY_STEP: [...] mm, the mean wrist move from action jH - 1 to jH
        (the first action of plan j + 1, j >= 1), NaN when T <= H; dexjax.schema.WITHIN_STEP:
        [...] mm, the mean over the other consecutive pairs, NaN when H = 1}.
    """
    wrist = jnp.asarray(actions)[..., WRIST_POS]
    step_mm = 1000.0 * jnp.linalg.norm(jnp.diff(wrist, axis=-2), axis=-1)  # [..., T-1]
    boundary = np.arange(1, wrist.shape[-2]) % cfg.execute == 0  # step i -> i+1 starts a plan
    mean = lambda mask: (jnp.sum(step_mm * mask, -1) / mask.sum() if mask.any()
                         else jnp.full(step_mm.shape[:-1], jnp.nan))
    return {S.BOUNDARY_STEP: mean(boundary), S.WITHIN_STEP: mean(~boundary)}


def num_plans(cfg: PolicyConfig, num_steps: int) -> int:
    """Plans needed for ``num_steps`` steps: ceil(T / H)."""
    return math.ceil(num_steps / cfg.execute)


def pad_mask(cfg: PolicyConfig, count) -> jax.Array:
    """[L] bool: True for the L - count leading (padded) buffer entries."""
    return jnp.arange(cfg.past_len) < cfg.past_len - count


def _check(cfg: PolicyConfig, num_steps: int, blend: str) -> None:
    if not isinstance(cfg, PolicyConfig):
        raise ValueError(f"expected a PolicyConfig, got {type(cfg).__name__}")
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    check_blend(blend, "the rollout's blend")


def initial_carry(cfg: PolicyConfig, env_state: Any, observe_fn: Callable) -> RolloutCarry:
    """Sense once after reset and fill the buffer with that state (count 1)."""
    s, o = observe_fn(env_state)
    return RolloutCarry(
        env=env_state,
        buffer=jnp.tile(s[None], (cfg.past_len, 1)),
        commanded=jnp.tile(s[None], (cfg.past_len, 1)),
        count=jnp.int32(1),
        object_pose=o,
        t=jnp.int32(0),
        previous=jnp.zeros((cfg.chunk_len, s.shape[-1]), s.dtype),
    )


def rollout(
    cfg: PolicyConfig,
    plan_fn: PlanFn,
    step_fn: Callable,
    observe_fn: Callable,
    env_state: Any,
    num_steps: int,
    real_robot: bool = False,
    record: bool = False,
    blend: str = "none",
) -> tuple[RolloutCarry, Trace | None]:
    """One closed-loop episode of ``num_steps`` steps from a freshly reset ``env_state``.

    Pure JAX: jit it (cfg, the functions, num_steps, real_robot and record static) and vmap it
    over env states for a batch of episodes.

    Args:
        cfg: the policy config (L, n, N, H).
        plan_fn: (buffer [L, A], object_pose [7], pad [L]) -> tau [N, A]; the buffer holds
            cfg.state_source's states (dexjax.spaces.plan_states).
        step_fn: (env_state, action [A]) -> env_state.
        observe_fn: env_state -> (robot_state [A], object_pose [7]).
        env_state: the state right after reset.
        num_steps: T, actions executed.
        real_robot: feed the commanded action back as the robot state (the paper's real-robot
            mode: no joint encoders); the object pose is still sensed.
        record: also return the Trace.
        blend: how each plan's actions meet the previous plan's (dexjax.evaluate.rollout.BLENDS).

    Returns:
        (final carry, Trace or None).
    """
    _check(cfg, num_steps, blend)

    def one_step(carry: RolloutCarry, action):
        live = carry.t < num_steps
        env = step_fn(carry.env, action)
        env = jax.tree.map(lambda new, old: jnp.where(live, new, old), env, carry.env)
        s, o = observe_fn(env)
        if real_robot:
            s = action.astype(carry.buffer.dtype)
        buffer = jnp.concatenate([carry.buffer[1:], s[None]], axis=0)
        commanded = jnp.concatenate([carry.commanded[1:], action[None].astype(buffer.dtype)], 0)
        carry = RolloutCarry(
            env=env,
            buffer=jnp.where(live, buffer, carry.buffer),
            commanded=jnp.where(live, commanded, carry.commanded),
            count=jnp.where(live, jnp.minimum(carry.count + 1, cfg.past_len), carry.count),
            object_pose=jnp.where(live, o, carry.object_pose),
            t=carry.t + live.astype(jnp.int32),
            previous=carry.previous,
        )
        return carry, (action, s)

    def one_plan(carry: RolloutCarry, _):
        seen = plan_states(carry.buffer, carry.commanded, cfg.state_source)
        tau = plan_fn(seen, carry.object_pose, pad_mask(cfg, carry.count))
        acts = executed_actions(cfg, tau, carry.previous, carry.t > 0, blend)
        carry, (acts, states) = jax.lax.scan(one_step, carry.replace(previous=tau), acts)
        return carry, (acts, states, tau) if record else None

    carry = initial_carry(cfg, env_state, observe_fn)
    carry, out = jax.lax.scan(one_plan, carry, None, length=num_plans(cfg, num_steps))
    if not record:
        return carry, None
    acts, states, plans = out
    return carry, Trace(
        actions=acts.reshape(-1, acts.shape[-1])[:num_steps],
        states=states.reshape(-1, states.shape[-1])[:num_steps],
        plans=plans,
    )


def rollout_python(
    cfg: PolicyConfig, plan_fn: Callable, env: Any, num_steps: int, real_robot: bool = False,
    blend: str = "none",
) -> dict[str, np.ndarray]:
    """The same loop in Python over a stateful env (already reset) with ``step(action)`` and
    ``observe() -> (robot_state [A], object_pose [7])``, e.g. dexjax.sim.cenv.CEnv.

    plan_fn takes and returns numpy-convertible arrays (a jitted plan function is fine).

    Returns:
        {"actions": [T, A], "states": [T, A], "plans": [P, N, A]} as numpy arrays.
    """
    batch_plan = lambda b, o, p: np.asarray(plan_fn(b[0], o[0], p[0]))[None]
    out = rollout_python_batch(cfg, batch_plan, [env], num_steps, real_robot, blend)
    return {k: v[0] for k, v in out.items()}


def rollout_python_batch(
    cfg: PolicyConfig, plan_fn: Callable, envs: list, num_steps: int, real_robot: bool = False,
    blend: str = "none",
) -> dict[str, np.ndarray]:
    """``rollout_python`` over several envs in lockstep, with one batched plan call per plan:
    plan_fn(buffers [B, L, A], object_poses [B, 7], pads [B, L]) -> taus [B, N, A].

    Returns:
        {"actions": [B, T, A], "states": [B, T, A], "plans": [B, P, N, A]} as numpy arrays.
    """
    _check(cfg, num_steps, blend)
    obs = [tuple(np.asarray(x) for x in env.observe()) for env in envs]
    buffers = [[s] * cfg.past_len for s, _ in obs]
    commanded = [[s] * cfg.past_len for s, _ in obs]
    objs = [o for _, o in obs]
    count = 1
    actions, states, plans = [], [], []
    while len(actions) < num_steps:
        pad = np.broadcast_to(np.arange(cfg.past_len) < cfg.past_len - count,
                              (len(envs), cfg.past_len))
        seen = np.stack([np.stack(b) for b in buffers])
        if cfg.state_source != "sensed":
            seen = np.asarray(plan_states(jnp.asarray(seen), jnp.asarray(np.stack(
                [np.stack(c) for c in commanded])), cfg.state_source), seen.dtype)
        tau = np.asarray(plan_fn(seen, np.stack(objs), pad))
        todo = executed_actions(cfg, tau, plans[-1] if plans else tau, np.asarray(bool(plans)),
                                blend)
        plans.append(tau)
        for k in range(cfg.execute):  # Algorithm 1: tau[L - n + k], 1-based
            if len(actions) == num_steps:
                break
            a = todo[:, k]
            sensed = []
            for i, env in enumerate(envs):
                env.step(a[i])
                s, objs[i] = (np.asarray(x) for x in env.observe())
                if real_robot:
                    s = a[i].astype(buffers[i][0].dtype)
                buffers[i] = buffers[i][1:] + [s]
                commanded[i] = commanded[i][1:] + [a[i].astype(s.dtype)]
                sensed.append(s)
            count = min(count + 1, cfg.past_len)
            actions.append(a)
            states.append(np.stack(sensed))
    return {"actions": np.stack(actions, 1), "states": np.stack(states, 1),
            "plans": np.stack(plans, 1)}
