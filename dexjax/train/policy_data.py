"""The policy's training data: normalisation, all demo frames on the device, and its windows.

Shape letters: F frames of all demos concatenated, W training windows, D demos, B batch, L past
states, N chunk length, A = 25 action dims, O the object input's size (PolicyConfig.object_dim).

Windows (the convention of dexjax.models.policy, shared with dexjax.evaluate.rollout): a window is
anchored at a demo frame t (every t = 0 .. T-1 of every demo).
    input:  robot_state[t-L+1 .. t] [L, A] and the object input at t [O] (dexjax.spaces.
            object_features of the policy's object_input: object_pose[t] [7], with
            "pose_reach" also its position from the wrist of the state at t); frames before the
            demo's first are the first state repeated, flagged in ``state_pad`` (True = padding);
    target: actions[t-L+n .. t-L+n+N-1] [N, A]; frames outside the demo are the first / last
            action repeated (holding still), flagged in ``target_pad``; in the policy's
            chunk_frame: for "anchor", relative to robot_state[t-L+n] (the state sensed just
            before the chunk's first action, buffer index n - 1: where the closed loop takes
            the same anchor, dexjax.evaluate.make_plan_fn), clipped into the demo like the
            states.
``Demo.robot_state[t]`` is the state measured before the action of frame t is commanded (as
dexjax.sim.demos records it), so robot_state[t] follows actions[t-1]: the L states are those
reached by actions[t-L .. t-1], and the chunk is that action window shifted by n. Its entries
tau[L-n .. L-n+H-1] (0-based; the paper's tau[L-n+k], k = 1..H) are then actions[t .. t+H-1],
which the closed loop executes after sensing frame t.

Chunks are normalised with the chunk mean/std the VAE was trained with, input states with the
prior's state mean/std (both saved with the VAE), the object input with the demos' own mean/std
(std clipped at STD_FLOOR = 1e-2); all saved with the checkpoint. Both heads see the same inputs
and targets.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax.data.windows import STD_FLOOR
from dexjax.models.policy import PolicyConfig
from dexjax.sim import noise
from dexjax.spaces import ACTION_DIM, chunk_in_frame, object_features, plan_states
from dexjax.train.policy_config import PolicyTrainConfig, batch_rows, steps_per_epoch


@struct.dataclass
class Normalizer:
    """Per-dimension statistics. action_mean/std [A]: chunks in their frame (the VAE's);
    state_mean/std [A]: robot states (the prior's frames); object_mean/std [O] of the object
    input (dexjax.spaces.object_features; the demos')."""

    action_mean: jax.Array
    action_std: jax.Array
    state_mean: jax.Array
    state_std: jax.Array
    object_mean: jax.Array
    object_std: jax.Array

    def states(self, x: jax.Array) -> jax.Array:
        return (x - self.state_mean) / self.state_std

    def chunks(self, tau: jax.Array) -> jax.Array:
        """Chunk in physical units (in its frame) -> normalised."""
        return (tau - self.action_mean) / self.action_std

    def object_pose(self, x: jax.Array) -> jax.Array:
        return (x - self.object_mean) / self.object_std

    def actions_back(self, tau: jax.Array) -> jax.Array:
        """Normalised chunk -> physical units."""
        return tau * self.action_std + self.action_mean


@struct.dataclass
class PolicyData:
    """All demo frames on the device plus the window positions (no materialised windows).

    states, actions: [F, A] physical units (world); object_pose: [F, 7] physical (world);
    frame: [W] int32 global index of each window's latest state t; first, last: [W] int32 global
    index of the first and last frame of that demo; demo_first, demo_windows: [D] int32 index of
    each demo's first window and its number of windows (its windows are contiguous); norm: the
    Normalizer applied per batch."""

    norm: Normalizer
    states: jax.Array
    actions: jax.Array
    object_pose: jax.Array
    frame: jax.Array
    first: jax.Array
    last: jax.Array
    demo_first: jax.Array
    demo_windows: jax.Array

    @property
    def num_windows(self) -> int:
        return int(self.frame.shape[0])

    @property
    def num_demos(self) -> int:
        return int(self.demo_first.shape[0])


@struct.dataclass
class Batch:
    """states [B, L, A], state_pad [B, L] bool, object_pose [B, O] (the object input), target
    [B, N, A], target_pad [B, N] bool; all normalised."""

    states: jax.Array
    state_pad: jax.Array
    object_pose: jax.Array
    target: jax.Array
    target_pad: jax.Array


def demo_object_features(demo, object_input: str) -> np.ndarray:
    """[T, O] the policy's object input at every frame of a demo: object_features (of kind
    ``object_input``) of the object pose and the robot state sensed with it."""
    return np.asarray(object_features(jnp.asarray(demo.object_pose, jnp.float32),
                                      jnp.asarray(demo.robot_state, jnp.float32), object_input))


def make_normalizer(action_mean, action_std, state_mean, state_std, demos: Sequence,
                    object_input: str = PolicyConfig.object_input) -> Normalizer:
    """The VAE's chunk and state statistics plus the mean/std over ``demos`` of the object input
    ``object_input`` (PolicyConfig.object_input)."""
    obj = np.concatenate([demo_object_features(d, object_input) for d in demos], dtype=np.float64)
    if not np.all(np.isfinite(obj)):
        raise ValueError("demos: object_pose has NaN or infinite values")
    stats = []
    for name, mean, std in (("action", action_mean, action_std), ("state", state_mean, state_std)):
        mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        if mean.shape != (ACTION_DIM,) or std.shape != (ACTION_DIM,) or np.any(std <= 0):
            raise ValueError(
                f"{name} mean/std: expected [25] with std > 0, got {mean.shape}, {std.shape}"
            )
        stats += [jnp.asarray(mean), jnp.asarray(std)]
    return Normalizer(
        *stats,
        jnp.asarray(obj.mean(0), jnp.float32),
        jnp.asarray(np.maximum(obj.std(0), STD_FLOOR), jnp.float32),
    )


def make_policy_data(demos: Sequence, norm: Normalizer) -> PolicyData:
    """Concatenate the demos (normalised) and list the window anchors t = 0 .. T-1 of each."""
    if len(demos) == 0:
        raise ValueError("make_policy_data: no demos given")
    states, actions, obj, frame, first, last, starts = [], [], [], [], [], [], []
    offset = 0
    for i, d in enumerate(demos):
        t = d.num_frames
        if t < 2:
            raise ValueError(f"demo {i} ({d.meta.get('name', '?')}) has {t} frames; expected >= 2")
        for name in ("actions", "robot_state", "object_pose"):
            if not np.all(np.isfinite(getattr(d, name))):
                raise ValueError(f"demo {i} ({d.meta.get('name', '?')}): {name} has NaN values")
        states.append(np.asarray(d.robot_state, np.float32))
        actions.append(np.asarray(d.actions, np.float32))
        obj.append(np.asarray(d.object_pose, np.float32))
        frame.append(offset + np.arange(t))
        first.append(np.full(t, offset))
        last.append(np.full(t, offset + t - 1))
        starts.append(offset)
        offset += t
    cat = lambda xs, dt=jnp.float32: jnp.asarray(np.concatenate(xs), dt)
    return PolicyData(
        norm=norm,
        states=cat(states),
        actions=cat(actions),
        object_pose=cat(obj),
        frame=cat(frame, jnp.int32),
        first=cat(first, jnp.int32),
        last=cat(last, jnp.int32),
        demo_first=jnp.asarray(starts, jnp.int32),
        demo_windows=jnp.asarray([d.num_frames for d in demos], jnp.int32),
    )


def window_indices(cfg: PolicyConfig, t, first, last):
    """Frame indices of one window anchored at t (ints or [B] arrays, broadcast on a last axis).

    Returns:
        (state_idx [..., L], state_pad [..., L], target_idx [..., N], target_pad [..., N]):
        indices clipped into [first, last], pads True where the raw index fell outside.
    """
    t, first, last = (jnp.asarray(x)[..., None] for x in (t, first, last))
    si = t - cfg.past_len + 1 + jnp.arange(cfg.past_len)
    ti = t - cfg.past_len + cfg.shift + jnp.arange(cfg.chunk_len)
    return (
        jnp.clip(si, first, last),
        si < first,
        jnp.clip(ti, first, last),
        (ti < first) | (ti > last),
    )


def gather_batch(data: PolicyData, cfg: PolicyConfig, widx: jax.Array,
                 key: jax.Array | None = None, obs_noise: float = 0.0) -> Batch:
    """The windows ``widx`` [B] (indices into data.frame) as a Batch; jit-able.

    With ``key`` and ``obs_noise`` > 0 the window is seen as the closed loop would see it under
    the evaluation's observation noise (dexjax.sim.noise, ``obs_noise`` x the paper's sigmas,
    one draw per state frame and its object pose): the input states, the object input and the
    anchor are noisy, and the target chunk is expressed relative to that noisy anchor, so that
    anchor (+) target is still the demo's world chunk. The states are then ``cfg.state_source``'s
    (dexjax.spaces.plan_states, with the demo's commanded actions), as at execution."""
    t = data.frame[widx]
    first = data.first[widx]
    si, spad, ti, tpad = window_indices(cfg, t, first, data.last[widx])
    states, obj = data.states[si], data.object_pose[si]  # [B, L, A], [B, L, 7]
    if key is not None and obs_noise > 0:
        eps = jax.random.normal(key, si.shape + (noise.NUM_NOISE,))
        noisy = lambda s, o, e: noise.apply_noise(jnp, s, o, e, obs_noise)
        states, obj = jax.vmap(jax.vmap(noisy))(states, obj, eps)
    # the action in force at each state is the one before it (the demo's start action at first)
    commanded = data.actions[jnp.maximum(si - 1, first[:, None])]
    states = plan_states(states, commanded, cfg.state_source)
    return Batch(
        states=data.norm.states(states),
        state_pad=spad,
        object_pose=data.norm.object_pose(object_features(obj[:, -1], states[:, -1],
                                                          cfg.object_input)),
        target=data.norm.chunks(chunk_in_frame(data.actions[ti], states[:, cfg.anchor_index],
                                               cfg.chunk_frame)),
        target_pad=tpad,
    )


def one_window_per_demo(key: jax.Array, demo_first: jax.Array,
                        demo_windows: jax.Array) -> jax.Array:
    """[D] int32: one window of each demo, at a uniformly random anchor frame (ACT's
    EpisodicDataset), in a random order (its shuffled DataLoader). demo_first, demo_windows [D]
    as in PolicyData."""
    k_t, k_order = jax.random.split(key)
    widx = demo_first + jax.random.randint(k_t, demo_first.shape, 0, demo_windows)
    return jax.random.permutation(k_order, widx)


def epoch_windows(cfg: PolicyTrainConfig, data: PolicyData,
                  key: jax.Array) -> tuple[jax.Array, jax.Array | None]:
    """The windows of one epoch of ``cfg.epoch_unit`` in steps: (widx [S, B] indices into
    data.frame, valid [S, B] bool or None), S = steps_per_epoch, B = batch_rows. "windows": a
    random permutation of all W windows, its first S x B (valid None: every row is real).
    "act": ``one_window_per_demo``, then rows of window 0 to fill the last batch, flagged False
    in ``valid`` (masked out of the loss). Jit-able (W, D static)."""
    w, d = data.num_windows, data.num_demos
    b, steps = batch_rows(cfg, w, d), steps_per_epoch(cfg, w, d)
    if cfg.epoch_unit == "windows":
        return jax.random.permutation(key, w)[: steps * b].reshape(steps, b), None
    widx = one_window_per_demo(key, data.demo_first, data.demo_windows)
    widx = jnp.concatenate([widx, jnp.zeros(steps * b - d, widx.dtype)])
    return widx.reshape(steps, b), (jnp.arange(steps * b) < d).reshape(steps, b)
