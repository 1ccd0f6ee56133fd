"""One MJX batch shared by tests/test_scene.py and tests/test_grasp.py (compiled and run once per
pytest session: MJX compiles and runs slowly on a 2-core CPU).

Worlds 0..7: random in-range controls from the scripted grasp's start pose (scene tests);
worlds 8..11: the scripted grasp from four cube starts (grasp test). All [T, 25] with T the
script's length (190 frames x 8 substeps = 1520 physics steps).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scripted_replay as replay

from dexjax import spaces
from dexjax.hand import model as M
from dexjax.sim import scripted as S

CFG = S.ScriptedGraspConfig()
T = CFG.num_frames
N_RANDOM = 8
N_GRASP = 4
REST = np.array([0.0, 0.0, 0.05])


def random_actions(m, n, seed):
    """[n, T, 25] random in-range controls: hand targets uniform in ctrlrange, redrawn every
    frame after the first (frame 0 is the script's open start pose, which also sets the initial
    joint angles: a random start could put the thumb inside a finger); the wrist on a smooth
    random path (+-4 cm, +-0.25 rad) around the script's start pose above and behind the cube."""
    rng = np.random.default_rng(seed)
    start = np.asarray(S.scripted_grasp(REST, CFG)[0])
    lo, hi = m.actuator_ctrlrange.T
    t = np.arange(T) / CFG.fps
    palm_up = np.asarray(spaces.quat_to_matrix(np.array(S.PALM_UP_QUAT)))
    out = np.zeros((n, T, 25))
    for b in range(n):
        hand = rng.uniform(lo, hi, size=(T, 16))
        hand[0] = start[spaces.HAND]
        f, ph = rng.uniform(0.2, 1.0, (2, 6)), rng.uniform(0, 2 * np.pi, (2, 6))
        wave = np.sin(2 * np.pi * f[0] * t[:, None] + ph[0])
        pos = start[spaces.WRIST_POS] + 0.04 * wave[:, :3]
        rot = np.asarray(spaces.axis_angle_to_matrix(0.25 * wave[:, 3:])) @ palm_up
        out[b] = np.asarray(spaces.make_action(hand, pos, rot))
    return out


def cube_starts(n, seed):
    """n cube starts (centre, m) within +-3 cm of the scene's cube position, the first at it."""
    rng = np.random.default_rng(seed)
    xy = np.concatenate([np.zeros((1, 2)), rng.uniform(-0.03, 0.03, size=(n - 1, 2))])
    return np.concatenate([xy, np.full((n, 1), REST[2])], axis=1)


@functools.lru_cache(maxsize=1)
def run_batch():
    """dict: actions [B, T, 25], cube_start [B, 3], cube [B, T, 3], qpos [B, T, nq] (MJX)."""
    m = M.load_scene_mjmodel()
    starts = np.concatenate([np.tile(REST, (N_RANDOM, 1)), cube_starts(N_GRASP, seed=2)])
    grasp = np.asarray(jax.vmap(S.scripted_grasp)(jnp.asarray(starts[N_RANDOM:])))
    actions = np.concatenate([random_actions(m, N_RANDOM, seed=0), grasp])
    mx, rollout = replay.make_rollout_mjx(m)
    d0 = replay.initial_states_mjx(m, actions[:, 0], starts)
    cube, qpos = jax.jit(jax.vmap(rollout, in_axes=(None, 0, 0)))(
        mx, d0, jnp.asarray(actions, dtype=jnp.float32)
    )
    return {"actions": actions, "cube_start": starts, "cube": np.asarray(cube),
            "qpos": np.asarray(qpos)}  # fmt: skip
