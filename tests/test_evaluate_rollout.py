"""The closed loop of Algorithm 1 on a toy env of plain JAX functions and hand-made policies whose
chunks are known: the executed indices (the paper's tau[L-n+k], k = 1..H), the padding at the
start, the H check, the real-robot mode, jit + vmap against the Python loop, and agreement with the
training windows (an oracle policy that returns the training target replays the demo exactly)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from dexjax.data.containers import Demo
from dexjax.evaluate.rollout import num_plans, rollout, rollout_python
from dexjax.models.policy import PolicyConfig, execute_slice
from dexjax.train.policy_data import gather_batch, make_normalizer, make_policy_data

A = 25
# the loop's mechanics on the buffer as sensed (the markers read it); "estimate" has its own test
CFG = PolicyConfig(head="direct", past_len=4, shift=2, chunk_len=8, execute=3, d_model=8, heads=1,
                   ff=8, state_source="sensed")


# ---------------------------------------------------------------- toy env: state = last action


@struct.dataclass
class ToyState:
    last: jax.Array  # [A] the last action executed (or the start state)
    t: jax.Array  # steps taken
    key: jax.Array
    noise: jax.Array


def toy_reset(key, noise=0.0, start=None):
    """start: the state at reset; by default zeros with component 24 = -1 (the frame number of
    the action that led to it: the one before frame 0)."""
    start = jnp.zeros(A).at[24].set(-1.0) if start is None else jnp.asarray(start, jnp.float32)
    return ToyState(start, jnp.int32(0), key, jnp.float32(noise))


def toy_step(state, action):
    return state.replace(last=action, t=state.t + 1)


def toy_observe(state):
    """robot state = last action + noise (component 24 exact: the frame of that action, t - 1, at
    frame t); object pose = [t, 0, ...]."""
    eps = state.noise * jax.random.normal(jax.random.fold_in(state.key, state.t), (A,))
    s = (state.last + eps).at[24].set(state.last[24])
    return s, jnp.zeros(7).at[0].set(state.t.astype(jnp.float32))


class ToyCEnv:
    """The toy env as a stateful object (the CEnv protocol) for rollout_python."""

    def __init__(self, state):
        self.state = state

    def step(self, action):
        self.state = toy_step(self.state, jnp.asarray(action))

    def observe(self):
        return tuple(np.asarray(x) for x in toy_observe(self.state))


def marker_plan(cfg):
    """A hand-made policy: tau[j] = [j, #padded, last state's component 3, 0.5 j + o[0], 0...,
    frame], frame = the frame whose action tau[j] stands for: t - L + n + j, where the latest
    state is of frame t = buffer[-1, 24] + 1."""

    def plan(buffer, obj, pad):
        j = jnp.arange(cfg.chunk_len, dtype=jnp.float32)
        tau = jnp.zeros((cfg.chunk_len, A))
        tau = tau.at[:, 0].set(j)
        tau = tau.at[:, 1].set(jnp.sum(pad).astype(jnp.float32))
        tau = tau.at[:, 2].set(buffer[-1, 3])
        tau = tau.at[:, 3].set(0.5 * j + obj[0])
        t = buffer[-1, 24] + 1
        return tau.at[:, 24].set(t - cfg.past_len + cfg.shift + j)

    return plan


def run_jit(cfg, steps, noise=0.0, real_robot=False, key=0):
    fn = jax.jit(
        lambda k: rollout(
            cfg,
            marker_plan(cfg),
            toy_step,
            toy_observe,
            toy_reset(k, noise),
            steps,
            real_robot,
            record=True,
        )
    )
    return fn(jax.random.PRNGKey(key))


@pytest.mark.parametrize(
    "cfg",
    [
        CFG,
        dataclasses.replace(CFG, past_len=6, shift=6, execute=7),
        # n = 0 has no sensed state before the chunk to anchor it on: the world-frame chunks
        # (the rollout itself executes the plan's chunk as given, in either frame)
        dataclasses.replace(CFG, past_len=3, shift=0, execute=1, chunk_frame="absolute"),
    ],
)
def test_executes_the_indices_of_algorithm_1(cfg):
    steps = 10
    carry, trace = run_jit(cfg, steps)
    # the k-th action of every plan is the paper's tau[L - n + k] (1-based) = 0-based L - n + k - 1
    k = np.arange(steps) % cfg.execute + 1
    np.testing.assert_array_equal(np.asarray(trace.actions[:, 0]), cfg.past_len - cfg.shift + k - 1)
    assert list(range(*execute_slice(cfg).indices(cfg.chunk_len))) == list(
        cfg.past_len - cfg.shift + np.arange(1, cfg.execute + 1) - 1
    )
    # ... which are the actions of frames t .. t + H - 1: the episode executes frames 0 .. T - 1
    np.testing.assert_array_equal(np.asarray(trace.actions[:, 24]), np.arange(steps))
    assert int(carry.t) == steps and int(carry.env.t) == steps
    assert trace.plans.shape == (num_plans(cfg, steps), cfg.chunk_len, A)


def test_padding_at_the_start():
    cfg = dataclasses.replace(CFG, past_len=6, shift=3, chunk_len=8, execute=2)
    _, trace = run_jit(cfg, 12)
    pads = np.asarray(trace.plans[:, 0, 1])
    # plan p sees 1 + p * H real states: L - that many are padding, then none
    expected = np.maximum(cfg.past_len - (1 + np.arange(len(pads)) * cfg.execute), 0)
    np.testing.assert_array_equal(pads, expected)
    # the buffer of the first plan is the reset state repeated: frame 0 everywhere
    np.testing.assert_array_equal(
        np.asarray(trace.plans[0, :, 24]), -cfg.past_len + cfg.shift + np.arange(cfg.chunk_len)
    )


def test_h_check():
    with pytest.raises(ValueError, match=r"H < n \+ N - L"):
        PolicyConfig(past_len=10, shift=5, chunk_len=15, execute=10)
    PolicyConfig(past_len=10, shift=5, chunk_len=15, execute=9)
    with pytest.raises(ValueError, match="shift n=5 > past_len L=4"):
        PolicyConfig(past_len=4, shift=5, chunk_len=15, execute=2)


def test_real_robot_mode_feeds_back_the_commanded_actions():
    _, clean = run_jit(CFG, 9, noise=0.0)
    _, noisy = run_jit(CFG, 9, noise=0.1)
    _, robot = run_jit(CFG, 9, noise=0.1, real_robot=True)
    np.testing.assert_array_equal(np.asarray(robot.states), np.asarray(robot.actions))
    assert not np.allclose(np.asarray(noisy.states[:, :24]), np.asarray(noisy.actions[:, :24]))
    np.testing.assert_array_equal(np.asarray(clean.states), np.asarray(clean.actions))
    # the policy saw the commanded value (component 3 = 0.5 * index), not a noisy one
    np.testing.assert_array_equal(
        np.asarray(robot.plans[1:, 0, 2]),
        np.asarray(robot.actions[CFG.execute - 1 :: CFG.execute, 3])[: len(robot.plans) - 1],
    )


@pytest.mark.parametrize("real_robot", [False, True])
def test_jitted_loop_equals_python_loop(real_robot):
    steps, noise = 11, 0.05
    _, trace = run_jit(CFG, steps, noise=noise, real_robot=real_robot, key=3)
    plan = jax.jit(marker_plan(CFG))
    out = rollout_python(
        CFG, plan, ToyCEnv(toy_reset(jax.random.PRNGKey(3), noise)), steps, real_robot=real_robot
    )
    np.testing.assert_allclose(out["actions"], np.asarray(trace.actions), atol=1e-6)
    np.testing.assert_allclose(out["states"], np.asarray(trace.states), atol=1e-6)
    np.testing.assert_allclose(out["plans"], np.asarray(trace.plans), atol=1e-6)


def test_vmapped_episodes_equal_one_by_one():
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    episode = lambda k: (
        rollout(CFG, marker_plan(CFG), toy_step, toy_observe, toy_reset(k, 0.1), 8, record=True)[
            1
        ].states
    )
    batched = jax.jit(jax.vmap(episode))(keys)
    for i in range(4):
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(jax.jit(episode)(keys[i])), atol=1e-6
        )


def test_bad_num_steps():
    with pytest.raises(ValueError, match="num_steps"):
        rollout(CFG, marker_plan(CFG), toy_step, toy_observe, toy_reset(jax.random.PRNGKey(0)), 0)


@pytest.mark.parametrize("chunk_frame", ["absolute", "anchor"])
def test_oracle_policy_replays_the_demo(chunk_frame):
    """Training and inference agree: a policy that returns, for the buffer it is given, the
    training target of the window anchored at the buffer's last frame, turned back into world
    actions as dexjax.evaluate.make_plan_fn does (physical units; for "anchor" from the frame of
    the sensed state buffer[anchor_index]), replays the demo's actions, and at every plan its
    buffer and pad mask are the training window's. The demo pairs states and actions like
    dexjax.sim.demos: robot_state[t] is sensed before actions[t] (here robot_state[t] =
    actions[t - 1], the toy env's state). Exactly in the world frame; to float32 rounding of the
    wrist's rotation to and from the anchor frame otherwise."""
    from scipy.spatial.transform import Rotation

    from dexjax.spaces import chunk_to_world

    cfg = dataclasses.replace(CFG, past_len=5, shift=3, chunk_len=8, execute=4,
                              chunk_frame=chunk_frame)
    T = 30
    actions = np.arange(T, dtype=np.float32)[:, None] + 0.01 * np.arange(A, dtype=np.float32)
    actions[:, 0] = np.arange(T)  # the frame number (a hand joint: the same in both frames)
    # a moving, turning wrist (m, proper rot6d): what the anchor frame acts on
    actions[:, 16:19] = [0.4, -0.1, 0.2] + 0.005 * np.arange(T)[:, None] * [1.0, 2.0, -1.0]
    rot = Rotation.from_rotvec(np.arange(T)[:, None] * [0.05, -0.03, 0.08]).as_matrix()
    actions[:, 19:25] = np.concatenate([rot[:, :, 0], rot[:, :, 1]], axis=1)
    start = actions[0].copy()
    start[0] = -1.0
    states = np.concatenate([start[None], actions[:-1]])
    demo = Demo(actions, states, np.zeros((T, 7)) + [0, 0, 0, 1, 0, 0, 0], 30.0)
    # chunk and state statistics differ: each is undone / applied where it belongs
    norm = make_normalizer(np.full(A, 0.25), np.full(A, 2.0), np.full(A, -0.5), np.full(A, 4.0),
                              [demo])
    data = make_policy_data([demo], norm)
    assert data.num_windows == T

    def oracle(buffer, obj, pad):
        t = jnp.round(buffer[-1, 0]).astype(jnp.int32) + 1
        b = gather_batch(data, cfg, t[None])  # window t (one demo: window index = frame)
        # (the sensed states are the executed actions: exact in the world frame, to float32
        # rounding after the round trip through the anchor frame)
        tol = 0.0 if chunk_frame == "absolute" else 1e-5
        mismatch = (jnp.any(jnp.abs(b.states[0] - norm.states(buffer)) > tol)
                    | jnp.any(b.state_pad[0] != pad))
        tau = chunk_to_world(norm.actions_back(b.target[0]), buffer[cfg.anchor_index],
                             cfg.chunk_frame)
        return tau + 1000.0 * mismatch

    _, trace = jax.jit(
        lambda k: rollout(
            cfg, oracle, toy_step, toy_observe, toy_reset(k, 0.0, start), T, record=True
        )
    )(jax.random.PRNGKey(0))
    got = np.asarray(trace.actions)
    assert np.all(np.abs(got - actions) < 1.0)  # no plan saw a buffer unlike its training window
    if chunk_frame == "absolute":
        np.testing.assert_array_equal(got, actions)
    else:
        np.testing.assert_array_equal(got[:, :16], actions[:, :16])  # joints are not transformed
        np.testing.assert_allclose(got, actions, rtol=0, atol=1e-5)


def test_estimate_plans_see_commanded_plus_the_mean_offset():
    """state_source "estimate": every plan's buffer is commanded + the mean sensed-minus-commanded
    offset of that buffer (numpy reference), in the jitted loop and in the Python loop alike; the
    commanded entries before the first action are the state sensed at reset."""
    from dexjax.spaces import estimate_states

    cfg = dataclasses.replace(CFG, state_source="estimate")
    seen = []

    def plan(buffer, obj, pad):
        seen.append(np.asarray(buffer))
        return np.asarray(marker_plan(cfg)(jnp.asarray(buffer), jnp.asarray(obj), pad))

    env = ToyCEnv(toy_reset(jax.random.PRNGKey(3), noise=0.05))
    s0 = np.asarray(toy_observe(env.state)[0])
    out = rollout_python(cfg, plan, env, 9)
    sensed = np.concatenate([np.tile(s0, (cfg.past_len, 1)), out["states"]])
    commanded = np.concatenate([np.tile(s0, (cfg.past_len, 1)), out["actions"]])
    for p, buf in enumerate(seen):
        t = p * cfg.execute + cfg.past_len  # index one past the latest state in the padded arrays
        sens, cmd = sensed[t - cfg.past_len:t], commanded[t - cfg.past_len:t]
        want = cmd.copy()
        want[:, :19] += (sens[:, :19] - cmd[:, :19]).mean(0)
        np.testing.assert_allclose(buf[:, :19], want[:, :19], atol=1e-5)
        np.testing.assert_allclose(
            buf, np.asarray(estimate_states(jnp.asarray(sens), jnp.asarray(cmd))), atol=1e-5)
    _, trace = run_jit(cfg, 9, noise=0.05, key=3)
    np.testing.assert_allclose(np.asarray(trace.plans), out["plans"], atol=1e-4)
