"""The evaluation glue on the real task: a policy whose plan is known (zero weights: every chunk
is the normalisation mean) evaluated on C MuJoCo equals the open-loop replay of that action; the
`dexjax evaluate` command writes its tables; MJX agrees with C MuJoCo (slow)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import schema as S
from dexjax.cli import main as cli_main
from dexjax.configs import save_json
from dexjax.evaluate.backends import (
    EpochEvaluator,
    EvalConfig,
    c_seed,
    evaluate_c,
    evaluate_mjx,
    make_plan_fn,
)
from dexjax.models.policy import PolicyConfig
from dexjax.results import read_csv
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig
from dexjax.train.policy_checkpoint import TrainedPolicy, TrainState, save_policy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Normalizer
from dexjax.train.policy_loop import init_state, make_optimizer

ENV = EnvConfig(episode_len=8)
PCFG = PolicyConfig(
    head="direct",
    past_len=3,
    shift=2,
    chunk_len=6,
    execute=2,
    d_model=16,
    heads=2,
    ff=16,
    enc_layers=1,
    dropout=0.0,
    chunk_frame="absolute",  # world chunks: a constant chunk is one fixed action (open loop)
)


def zero_policy(pcfg, action_mean, state_mean):
    """A direct policy with all weights zero: every normalised chunk is 0, i.e. the chunk mean."""
    cfg = PolicyTrainConfig(policy=pcfg, epochs=1)
    params = jax.tree.map(jnp.zeros_like, init_state(cfg, jax.random.PRNGKey(0)).params)
    d = pcfg.object_dim
    norm = Normalizer(jnp.asarray(action_mean, jnp.float32), jnp.ones(25),
                         jnp.asarray(state_mean, jnp.float32), jnp.ones(25), jnp.zeros(d),
                         jnp.ones(d))
    return TrainedPolicy(cfg, params, norm)


@pytest.fixture(scope="module")
def constant_policy():
    """A direct policy with all weights zero: every chunk is the action mean = the start pose."""
    env = CEnv(ENV)
    env.reset(0)
    start, _ = env.measure()
    policy = zero_policy(PCFG, start, start)
    return policy, np.asarray(policy.norm.action_mean, float)


def test_plan_fn_units(constant_policy):
    policy, mean = constant_policy
    tau = make_plan_fn(policy)(jnp.zeros((3, 25)), jnp.zeros(7), jnp.zeros(3, bool))
    np.testing.assert_allclose(np.asarray(tau), np.tile(mean, (6, 1)), atol=1e-6)


def test_plan_fn_turns_an_anchored_chunk_back_to_world():
    """chunk_frame "anchor": the plan is the chunk (physical units) taken from the frame of the
    sensed state buffer[anchor_index] = buffer[n - 1] back to world: wrist (p_a + R_a p_rel,
    R_a R_rel), joints unchanged; against plain numpy (scipy rotations)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    r_rel = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    rel = np.concatenate([rng.uniform(-1, 1, 16), [0.01, -0.02, 0.03], r_rel[:, 0], r_rel[:, 1]])
    policy = zero_policy(dataclasses.replace(PCFG, chunk_frame="anchor"), rel, np.zeros(25))
    r_buf = Rotation.random(3, random_state=1).as_matrix()
    buffer = np.concatenate([rng.uniform(-1, 1, (3, 16)), rng.uniform(-0.3, 0.3, (3, 3)),
                             r_buf[:, :, 0], r_buf[:, :, 1]], axis=1)
    tau = np.asarray(make_plan_fn(policy)(jnp.asarray(buffer, jnp.float32), jnp.zeros(7),
                                          jnp.zeros(3, bool)))
    a = buffer[PCFG.shift - 1]  # the anchor: buffer index n - 1
    r_a = r_buf[PCFG.shift - 1]
    rot = r_a @ r_rel
    want = np.concatenate([rel[:16], a[16:19] + r_a @ rel[16:19], rot[:, 0], rot[:, 1]])
    np.testing.assert_allclose(tau, np.tile(want, (PCFG.chunk_len, 1)), atol=1e-6)


def test_c_backend_equals_open_loop_replay(constant_policy):
    policy, mean = constant_policy
    ev = EvalConfig(episodes=2, noise=1.0, backend="c", seed=4)
    rows = evaluate_c(policy, ENV, ev, config="const", head="direct")
    assert [r["episode"] for r in rows] == [0, 1] and rows[0]["head"] == "direct"
    for r in rows:
        env = CEnv(dataclasses.replace(ENV, noise_scale=1.0))
        _, _, metrics = env.replay(
            np.tile(mean, (ENV.episode_len, 1)), seed=c_seed(4, r["episode"])
        )
        assert r["final_dist_m"] == pytest.approx(metrics[S.FINAL_DIST], abs=1e-5)
        assert (r["lifted"], r["success"], r["nan"]) == (
            metrics[S.LIFTED],
            metrics[S.SUCCESS],
            metrics[S.NAN],
        )


def test_evaluate_command(constant_policy, tmp_path, capsys):
    policy, _ = constant_policy
    state = TrainState(
        policy.params, make_optimizer(policy.cfg).init(policy.params), jnp.int32(0), jnp.int32(1)
    )
    save_policy(tmp_path / "ckpt", state, policy.norm, policy.cfg)
    save_json(ENV, tmp_path / "task.json")  # the task, saved beside a trained policy
    code = cli_main(
        [
            "evaluate",
            "--policy",
            str(tmp_path / "ckpt"),
            "--episodes",
            "3",
            "--noise",
            "0.5",
            "--backend",
            "c",
            "--env.episode-len",
            "4",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 0
    rows = read_csv(tmp_path / "out" / "tables" / "episodes.csv")
    agg = read_csv(tmp_path / "out" / "tables" / "aggregate.csv")
    assert len(rows) == 3 and {
        "config",
        "seed",
        "episode",
        "final_dist_m",
        "success",
        "lifted",
        "nan",
        "noise",
        "backend",
    } <= set(rows[0])
    assert agg[0]["episodes"] == 3 and agg[0]["noise"] == 0.5
    assert "final_dist_m" in capsys.readouterr().out


def test_epoch_evaluator(constant_policy):
    policy, _ = constant_policy
    ev = EpochEvaluator(
        dataclasses.replace(ENV, episode_len=4),
        {"clean": EvalConfig(episodes=2, noise=0.0), "noisy": EvalConfig(episodes=2, noise=1.0)},
        head="direct",
    )
    first = ev(policy, 1)
    second = ev(policy, 2)
    assert set(first) == {
        f"{c}/{k}"
        for c in ("clean", "noisy")
        for k in ("final_dist_m", "success_rate", "nan_episodes")
    }
    assert first == second  # same params, same episode seeds
    assert [(r["epoch"], r["config"]) for r in ev.rows][::2] == [
        (1, "clean"),
        (1, "noisy"),
        (2, "clean"),
        (2, "noisy"),
    ]


@pytest.mark.slow
def test_mjx_backend_agrees_with_c(constant_policy):
    policy, _ = constant_policy
    env_cfg = dataclasses.replace(ENV, cube_range=(0.0, 0.0))
    ev = EvalConfig(episodes=2, noise=0.0, backend="mjx", batch=2)
    mjx_rows = evaluate_mjx(policy, env_cfg, ev)
    c_rows = evaluate_c(policy, env_cfg, dataclasses.replace(ev, backend="c"))
    for a, b in zip(mjx_rows, c_rows):
        assert a["final_dist_m"] == pytest.approx(b["final_dist_m"], abs=2e-3)
        assert a["nan"] == b["nan"]
