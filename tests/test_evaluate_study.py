"""A study's evaluation (dexjax.evaluate.study): every seed at every noise level in one compiled
MJX program gives, per (seed, noise level), the rows evaluate_mjx gives for that seed's policy
(slow: three MJX compiles); on C MuJoCo the rows evaluate_c gives; StudyEvaluator keeps, writes
and reads back per-seed rows and returns what EpochEvaluator returns for each seed alone."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import schema as S
from dexjax.evaluate.backends import EpochEvaluator, EvalConfig, evaluate_c, evaluate_mjx
from dexjax.evaluate.study import (
    StudyEvaluator,
    condition_name,
    evaluate_study,
    make_study_episodes,
)
import dexjax.evaluate.study as study_module
from dexjax.models.policy import PolicyConfig
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig
from dexjax.train.policy_checkpoint import TrainedPolicy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Normalizer
from dexjax.train.policy_loop import init_state

ENV = EnvConfig(episode_len=10)
PCFG = PolicyConfig(head="direct", past_len=3, shift=2, chunk_len=6, execute=2, d_model=16,
                    heads=2, ff=16, enc_layers=1, dropout=0.0, chunk_frame="absolute")
SEEDS = (3, 7)
NOISE = (0.0, 1.0)


@pytest.fixture(scope="module")
def policies():
    """Two random-weight direct policies (init keys 0, 1) with one shared normalisation (actions
    around the start pose, 2 cm / 0.02 rad per unit), and their stacked form [2, ...]."""
    env = CEnv(ENV)
    env.reset(0)
    start = jnp.asarray(env.measure()[0], jnp.float32)
    d = PCFG.object_dim
    norm = Normalizer(start, jnp.full(25, 0.02), start, jnp.ones(25), jnp.zeros(d), jnp.ones(d))
    cfg = PolicyTrainConfig(policy=PCFG, epochs=1)
    singles = [TrainedPolicy(cfg, init_state(cfg, jax.random.PRNGKey(k)).params, norm)
               for k in range(len(SEEDS))]
    stacked = dataclasses.replace(singles[0], params=jax.tree.map(
        lambda *x: jnp.stack(x), *[p.params for p in singles]))
    return singles, stacked


def reference_rows(policy, seed, noise, backend, ev, **extra):
    """One (seed, noise level) evaluated alone, as evaluate_policy would label it."""
    ev = dataclasses.replace(ev, noise=noise, seed=seed, backend=backend)
    cols = {S.NOISE: noise, S.BACKEND: backend, S.REAL_ROBOT: False, S.HEAD: "direct",
            S.TRAIN_SEED: seed, **extra}
    run = evaluate_mjx if backend == "mjx" else evaluate_c
    return run(policy, ENV, ev, condition_name(noise), **cols)


def assert_rows_match(got, want, atol):
    """The same columns; floats (final distance m, motion mm) within ``atol`` (relative 1e-5:
    a plan compiled with its params as an argument rounds like the baked-in one only to float32
    precision), everything else (config, seed, episode, success, lifted, nan, labels) equal."""
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert list(a) == list(b)
        floats = [k for k, v in b.items() if isinstance(v, float)]
        assert {k: a[k] for k in a if k not in floats} == {k: b[k] for k in b if k not in floats}
        np.testing.assert_allclose([a[k] for k in floats], [b[k] for k in floats], rtol=1e-5,
                                   atol=atol, err_msg=str(floats))


def test_c_backend_gives_evaluate_c_rows_per_seed_and_noise(policies):
    singles, stacked = policies
    ev = EvalConfig(episodes=2, backend="c", num_steps=6)
    got = evaluate_study(stacked, SEEDS, ENV, ev, NOISE, **{S.NUM_DEMOS: 5})
    for rows, policy, seed in zip(got, singles, SEEDS):
        want = [r for n in NOISE
                for r in reference_rows(policy, seed, n, "c", ev, **{S.NUM_DEMOS: 5})]
        assert_rows_match(rows, want, atol=1e-6)


def test_study_evaluator_keeps_writes_and_reads_back_per_seed_rows(policies, tmp_path,
                                                                   monkeypatch):
    singles, stacked = policies
    ev = EvalConfig(episodes=2, backend="c", num_steps=4)
    paths = [tmp_path / f"s{s}" / "episodes.jsonl" for s in SEEDS]
    study = StudyEvaluator(ENV, ev, NOISE, SEEDS, paths, columns=lambda e: {S.STEPS: 10 * e},
                           **{S.HEAD: "direct"})
    first = study(stacked, 1)
    study(stacked, 2)
    with monkeypatch.context() as m:  # an epoch evaluated for every seed is not run again
        m.setattr(study_module, "evaluate_study", lambda *a, **k: pytest.fail("evaluated"))
        again = study(stacked, 1)
    for i, (policy, seed) in enumerate(zip(singles, SEEDS)):
        alone = EpochEvaluator(ENV, {condition_name(n): dataclasses.replace(ev, noise=n, seed=seed)
                                     for n in NOISE})(policy, 1)
        assert first[i] == alone == again[i]
        rows = study.logs[i].rows
        assert len(rows) == 2 * len(NOISE) * ev.episodes
        assert sorted({(r[S.EPOCH], r[S.STEPS]) for r in rows}) == [(1, 10), (2, 20)]
        assert {r[S.TRAIN_SEED] for r in rows} == {seed}
    back = StudyEvaluator(ENV, ev, NOISE, SEEDS, paths)
    assert [back.logs[i].rows for i in range(2)] == [study.logs[i].rows for i in range(2)]
    assert back.evaluated_epochs(0) == back.evaluated_epochs(1) == {1, 2}
    with monkeypatch.context() as m:  # nor after a restart (a run retrained from its start)
        m.setattr(study_module, "evaluate_study", lambda *a, **k: pytest.fail("evaluated"))
        assert back(stacked, 2) == study(stacked, 2)
    assert len(study(stacked, 3)[0]) == len(first[0])  # a new epoch is evaluated
    assert StudyEvaluator(ENV, ev, (0.0, 2.0), SEEDS, paths).evaluated_epochs(0) == set()


def test_a_policy_with_other_seed_count_is_refused(policies):
    _, stacked = policies
    with pytest.raises(ValueError, match="2 seeds, 3 seeds given"):
        evaluate_study(stacked, (1, 2, 3), ENV, EvalConfig(backend="c"), NOISE)


@pytest.mark.slow
def test_mjx_study_program_gives_evaluate_mjx_rows_per_seed_and_noise(policies):
    """2 seeds x 2 noise levels x 3 episodes in calls of 8 episodes (4 items of 2 seeds: two
    calls, the second padded) against evaluate_mjx per seed and noise level."""
    singles, stacked = policies
    ev = EvalConfig(episodes=3, backend="mjx", num_steps=8, batch=8)
    fn = make_study_episodes(stacked, ENV, ev)
    got = evaluate_study(stacked, SEEDS, ENV, ev, NOISE, episodes_fn=fn)
    for rows, policy, seed in zip(got, singles, SEEDS):
        want = [r for n in NOISE for r in reference_rows(policy, seed, n, "mjx", ev)]
        assert_rows_match(rows, want, atol=1e-5)
