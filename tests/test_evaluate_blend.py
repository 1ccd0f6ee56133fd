"""The cross-fade between consecutive plans (dexjax.models.policy.executed_actions) in the closed
loop, on the toy env and marker policy of test_evaluate_rollout, whose chunks are known: every
executed action against its analytic value; the JAX loop against the Python loop; and the
per-episode wrist steps (dexjax.evaluate.rollout.command_steps) on hand-made motions."""

import dataclasses

import jax
import numpy as np
import pytest

from dexjax import schema as S
from dexjax.evaluate.backends import EvalConfig
from dexjax.evaluate.rollout import blend_frames, command_steps, rollout, rollout_python
from tests.test_evaluate_rollout import CFG, ToyCEnv, marker_plan, toy_observe, toy_reset, toy_step


def run(cfg, steps, blend):
    fn = jax.jit(lambda k: rollout(cfg, marker_plan(cfg), toy_step, toy_observe, toy_reset(k),
                                   steps, record=True, blend=blend))
    return np.asarray(fn(jax.random.PRNGKey(0))[1].actions)


@pytest.mark.parametrize("cfg", [CFG, dataclasses.replace(CFG, execute=5)])
def test_crossfade_executes_the_analytic_blend_of_the_two_plans(cfg):
    """The marker chunk's component 0 is its index j; component 24 the frame it stands for. The
    plan H frames earlier predicts frame t + k - 1 at index L - n + H + k - 1 (or the chunk's last
    row, weighted 0, past the overlap), so the executed component 0 is w_k (L - n + k - 1) +
    (1 - w_k) (L - n + H + k - 1), w_k = k / (B + 1) for k <= B; the first plan runs as planned,
    and both plans agree on the frame, so component 24 stays the frame executed."""
    steps, start, h = 4 * cfg.execute, cfg.past_len - cfg.shift, cfg.execute
    b = blend_frames(cfg)
    assert b == min(h, cfg.chunk_len - start - h)
    acts = run(cfg, steps, "crossfade")
    k = np.arange(steps) % h + 1
    w = np.where(k <= b, k / (b + 1), 1.0)
    w[:h] = 1.0
    expected = w * (start + k - 1) + (1 - w) * (start + h + k - 1)
    np.testing.assert_allclose(acts[:, 0], expected, atol=1e-5)
    np.testing.assert_allclose(acts[:, 24], np.arange(steps), atol=1e-5)
    np.testing.assert_array_equal(run(cfg, steps, "none")[:, 0], start + k - 1)


def test_the_python_loop_blends_as_the_jax_loop():
    steps = 11
    out = rollout_python(CFG, jax.jit(marker_plan(CFG)), ToyCEnv(toy_reset(jax.random.PRNGKey(0))),
                         steps, blend="crossfade")
    np.testing.assert_allclose(out["actions"], run(CFG, steps, "crossfade"), atol=1e-5)


def test_a_blend_not_known_is_refused_naming_it():
    with pytest.raises(ValueError, match="'smooth'"):
        EvalConfig(blend="smooth")
    with pytest.raises(ValueError, match="'smooth'"):
        run(CFG, 4, "smooth")


def test_command_steps_on_a_hand_made_wrist_path():
    """H = 3: wrist x moves 1 mm per step inside plans and 10 mm into each new plan."""
    steps_mm = np.array([1, 1, 10, 1, 1, 10, 1, 1], float)  # step i: action i -> i + 1
    actions = np.zeros((2, 9, 25))
    actions[0, 1:, 16] = np.cumsum(steps_mm) / 1000
    actions[1, 1:, 17] = -2 * np.cumsum(steps_mm) / 1000  # along -y, twice as far
    out = {k: np.asarray(v) for k, v in command_steps(CFG, actions).items()}
    np.testing.assert_allclose(out[S.BOUNDARY_STEP], [10, 20], rtol=1e-5)
    np.testing.assert_allclose(out[S.WITHIN_STEP], [1, 2], rtol=1e-5)
    single = command_steps(CFG, actions[0, :3])  # one plan: no boundary
    assert np.isnan(single[S.BOUNDARY_STEP]) and np.isclose(single[S.WITHIN_STEP], 1)
