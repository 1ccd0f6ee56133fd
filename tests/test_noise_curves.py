"""Robustness curves (dexjax.evaluate.curves, experiments/noise_curves.py): the per-component noise
touches only its component, exactly as dexjax.sim.noise defines it; one batched evaluation over
levels gives the rows of per-level evaluations with the same seed (MJX bookkeeping against
evaluate_mjx with a stand-in episode function; C MuJoCo on a tiny policy; real MJX physics:
slow); the break rule on synthetic curves; the study end to end on the C backend."""

import dataclasses
import importlib.util
import json
import math
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import schema as S
from dexjax.evaluate import curves as C
from dexjax.evaluate.backends import EvalConfig, evaluate_c, evaluate_mjx, make_plan_fn
from dexjax.models.policy import PolicyConfig, init_policy
from dexjax.sim import noise
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig
from dexjax.train.policy_checkpoint import TrainedPolicy, TrainState, save_policy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Normalizer
from dexjax.train.policy_loop import make_optimizer
from tests.conftest import REPO

ENV = EnvConfig(episode_len=4)
# eps layout (dexjax.sim.noise.NUM_NOISE): joints | wrist pos | wrist rot | object pos | object rot
J, WP, WR, OP, OR = slice(0, 16), slice(16, 19), slice(19, 22), slice(22, 25), slice(25, 28)

_spec = importlib.util.spec_from_file_location("noise_curves",
                                               REPO / "experiments" / "noise_curves.py")
study = importlib.util.module_from_spec(_spec)
sys.modules["noise_curves"] = study  # dataclasses look their module up
_spec.loader.exec_module(study)


def _clean(seed=0):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    r = Rotation.random(random_state=rng).as_matrix()
    robot = np.concatenate([rng.uniform(-1, 1, 16), rng.uniform(-0.3, 0.3, 3), r[:, 0], r[:, 1]])
    q = Rotation.random(random_state=rng).as_quat()
    obj = np.concatenate([rng.uniform(-0.3, 0.3, 3), [q[3], q[0], q[1], q[2]]])
    return robot, obj, rng.standard_normal(noise.NUM_NOISE)


def _matrix(rot6d):
    """The rotation whose first two columns are rot6d [6] (orthonormal here)."""
    c0, c1 = rot6d[0:3], rot6d[3:6]
    return np.stack([c0, c1, np.cross(c0, c1)], axis=1)


def test_one_component_gets_exactly_its_noise_and_the_others_none():
    """Scale 2 on one component: that component as the module's sigmas define it (joints and
    positions: clean + 2 sigma eps; orientations: those of the full noise, a rotation by the
    rotation vector 2 sigma eps), every other entry exactly clean."""
    from scipy.spatial.transform import Rotation

    robot, obj, eps = _clean()
    full_r, full_o = noise.apply_noise(np, robot, obj, eps, 2.0)
    for comp in noise.COMPONENTS:
        r, o = noise.apply_noise(np, robot, obj, eps, noise.component_scale(2.0, comp))
        want_r = robot.copy()
        want_o = obj.copy()
        if comp == "joint":
            want_r[0:16] = robot[0:16] + 2.0 * noise.JOINT_SIGMA * eps[J]
        if comp == "pos":
            want_r[16:19] = robot[16:19] + 2.0 * noise.POS_SIGMA * eps[WP]
            want_o[0:3] = obj[0:3] + 2.0 * noise.POS_SIGMA * eps[OP]
        if comp == "rot":
            want_r[19:25], want_o[3:7] = full_r[19:25], full_o[3:7]
            rel = _matrix(r[19:25]) @ _matrix(robot[19:25]).T  # the noise's rotation
            np.testing.assert_allclose(Rotation.from_matrix(rel).as_rotvec(),
                                       2.0 * noise.ROT_SIGMA * eps[WR], atol=1e-12)
        np.testing.assert_array_equal(r, want_r, err_msg=comp)
        np.testing.assert_array_equal(o, want_o, err_msg=comp)
    np.testing.assert_array_equal(noise.component_scale(1.5, "pos"), [0.0, 1.5, 0.0])


def test_all_components_equals_the_scalar_scale_exactly():
    """The default behaviour is unchanged: a scale [s, s, s] is bit for bit the scalar s, in
    numpy (C MuJoCo) and in jax (MJX, float32, scale traced)."""
    robot, obj, eps = _clean(1)
    for a, b in zip(noise.apply_noise(np, robot, obj, eps, 1.7),
                    noise.apply_noise(np, robot, obj, eps, noise.component_scale(1.7))):
        np.testing.assert_array_equal(a, b)
    f = jax.jit(lambda s: noise.apply_noise(jnp, jnp.asarray(robot, jnp.float32),
                                            jnp.asarray(obj, jnp.float32),
                                            jnp.asarray(eps, jnp.float32), s))
    for a, b in zip(f(jnp.float32(1.7)), f(jnp.full(3, 1.7, jnp.float32))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_components_and_scales_are_named():
    robot, obj, eps = _clean(2)
    with pytest.raises(ValueError, match="'joints'"):
        noise.component_scale(1.0, "joints")
    with pytest.raises(ValueError, match="-1"):
        noise.component_scale(-1.0, "pos")
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        noise.apply_noise(np, robot, obj, eps, np.ones(2))
    with pytest.raises(ValueError, match="'depth'"):
        C.curve_levels((0.0, 1.0), ("all", "depth"))
    with pytest.raises(ValueError, match="nan"):
        C.curve_levels((0.0, math.nan))
    with pytest.raises(ValueError, match="distinct"):
        C.curve_levels((0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="0 among them"):
        study.NoiseCurvesConfig(scales=(1.0, 2.0))


def test_cenv_noise_mask_noises_only_its_component():
    noisy, quiet = CEnv(dataclasses.replace(ENV, noise_scale=1.0)), CEnv(
        dataclasses.replace(ENV, noise_scale=0.0))
    masked = CEnv(dataclasses.replace(ENV, noise_scale=1.0),
                  noise_mask=noise.component_scale(1.0, "pos"))
    for env in (noisy, quiet, masked):
        env.reset(7)
    (rn, on), (rq, oq), (rm, om) = noisy.observe(), quiet.observe(), masked.observe()
    np.testing.assert_array_equal(rm, np.concatenate([rq[:16], rn[16:19], rq[19:]]))
    np.testing.assert_array_equal(om, np.concatenate([on[:3], oq[3:]]))
    assert not np.array_equal(rn[16:19], rq[16:19])


def test_levels_and_their_batch():
    levels = C.curve_levels()
    assert len(levels) == 1 + 4 * 5 and levels[0] == ("all", 0.0)
    assert levels[1:6] == [("all", s) for s in (0.5, 1.0, 2.0, 3.0, 4.0)]
    assert levels[-1] == ("rot", 4.0)
    ids, scales = C.level_batch([("all", 0.0), ("joint", 2.0), ("rot", 0.5)], 3)
    np.testing.assert_array_equal(ids, [0, 1, 2] * 3)
    np.testing.assert_array_equal(scales, np.repeat([[0, 0, 0], [2, 0, 0], [0, 0, 0.5]], 3, 0))


def _fake_episodes(pol, keys, scales, timings=None):
    """Metrics that identify the episode key and its noise factors (no physics)."""
    k = np.asarray(keys, np.float64)
    s = np.asarray(scales, np.float64)
    dist = (k[:, 0] % 997 + k[:, 1] % 991) / 1e4 + s @ np.array([1.0, 10.0, 100.0])
    return {S.FINAL_DIST: dist, S.SUCCESS: dist < 0.1, S.LIFTED: k[:, 1] % 2 == 0,
            S.NAN: np.zeros(len(k), bool)}


def test_one_batched_mjx_call_gives_the_per_level_rows_of_evaluate_mjx():
    """Bookkeeping of the one MJX call (keys, level-major split, factors), against the standard
    per-level path evaluate_mjx (batches of 2 over 5 episodes), with an episode function that
    returns its inputs instead of physics (the physics: test_mjx_levels_equal_per_level_physics)."""
    levels = [("all", 0.0), ("all", 1.0), ("joint", 2.0), ("pos", 0.5), ("rot", 3.0)]
    ev = EvalConfig(episodes=5, backend="mjx", seed=11, batch=2)
    calls = []
    fn = lambda *a: calls.append(len(a[1])) or _fake_episodes(*a)
    batched = C.evaluate_levels_mjx(None, ENV, ev, levels, episodes_fn=fn, head="x")
    assert calls == [len(levels) * 5]  # one call
    for k, (comp, s) in enumerate(levels):
        per = evaluate_mjx(None, ENV, ev, C.level_name((comp, s)), component=comp, noise=s,
                           head="x", episodes_fn=lambda p, keys, f=noise.component_scale(s, comp):
                           _fake_episodes(p, keys, np.tile(f, (len(keys), 1))))
        assert batched[k * 5:(k + 1) * 5] == per


@pytest.fixture(scope="module")
def anchor_policy():
    """A direct policy with zero weights in the anchor frame: it holds the sensed (noisy) wrist
    pose and the start's joints, so what it does depends on the observation noise."""
    env = CEnv(ENV)
    env.reset(0)
    start, _ = env.measure()
    pcfg = PolicyConfig(head="direct", past_len=3, shift=2, chunk_len=6, execute=2, d_model=16,
                        heads=2, ff=16, enc_layers=1, dropout=0.0, chunk_frame="anchor")
    cfg = PolicyTrainConfig(policy=pcfg, epochs=1)
    shapes = jax.eval_shape(lambda k: init_policy(pcfg, k), jax.random.PRNGKey(0))
    params = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    rel = np.concatenate([start[:16], [0.0, 0.0, -0.01], [1, 0, 0, 0, 1, 0]])
    d = pcfg.object_dim
    norm = Normalizer(jnp.asarray(rel, jnp.float32), jnp.ones(25), jnp.zeros(25), jnp.ones(25),
                         jnp.zeros(d), jnp.ones(d))
    return TrainedPolicy(cfg, params, norm)


def test_c_levels_equal_per_level_evaluations(anchor_policy):
    policy = anchor_policy
    ev = EvalConfig(episodes=2, backend="c", seed=5)
    levels = [("all", 0.0), ("all", 4.0), ("pos", 4.0)]
    rows = C.evaluate_levels(policy, ENV, ev, levels, head="direct")
    assert {(r["component"], r["noise"], r["backend"]) for r in rows} == {
        (c, s, "c") for c, s in levels}
    plan = jax.jit(make_plan_fn(policy))
    for k, (comp, s) in enumerate(levels):
        env = CEnv(ENV, noise_mask=noise.component_scale(1.0, comp))
        per = evaluate_c(policy, ENV, dataclasses.replace(ev, noise=s), C.level_name((comp, s)),
                         env=env, plan_fn=plan, component=comp, noise=s, backend="c",
                         real_robot=False, head="direct")
        assert rows[k * 2:(k + 1) * 2] == per


@pytest.mark.slow
def test_mjx_levels_equal_per_level_physics(anchor_policy):
    """Real MJX: the one batched call over levels equals evaluate_mjx at each all-component
    level (same seed, same episode keys)."""
    policy = anchor_policy
    ev = EvalConfig(episodes=2, backend="mjx", seed=2, batch=2)
    levels = [("all", 0.0), ("all", 4.0), ("pos", 4.0)]
    rows = C.evaluate_levels_mjx(policy, ENV, ev, levels)
    for k, s in enumerate((0.0, 4.0)):
        per = evaluate_mjx(policy, ENV, dataclasses.replace(ev, noise=s))
        for a, b in zip(rows[k * 2:(k + 1) * 2], per):
            assert a["final_dist_m"] == pytest.approx(b["final_dist_m"], abs=1e-6)
            assert (a["success"], a["lifted"], a["nan"]) == (b["success"], b["lifted"], b["nan"])


def _curve(clean, his, comp="all", policy="p", clean_lo=None):
    lo = clean / 2 if clean_lo is None else clean_lo
    rows = [{"policy": policy, "component": "all", "noise": 0.0, "success_rate": clean,
             "success_rate_lo": lo, "success_rate_hi": clean}] if comp == "all" else []
    return rows + [{"policy": policy, "component": comp, "noise": s, "success_rate": hi / 2,
                    "success_rate_hi": hi} for s, hi in his.items()]


def test_break_rule_on_synthetic_curves():
    """Clean success 0.8: the threshold is 0.4; 0.4 itself is not below it; the smallest broken
    scale wins even when a larger one recovers; a clean success whose CI reaches 0 never
    breaks."""
    his = {0.5: 0.9, 1.0: 0.4, 2.0: 0.39, 3.0: 0.1, 4.0: 0.45}
    assert C.break_scale(_curve(0.8, his)) == 2.0
    assert C.break_scale(_curve(0.8, {1.0: 0.5, 2.0: 0.41})) is None
    assert C.break_scale(_curve(0.0, {1.0: 0.0})) is None  # no clean success: cannot break
    assert C.break_scale(_curve(0.1, {1.0: 0.0}, clean_lo=0.0)) is None  # not told from none
    assert C.break_scale(_curve(0.8, {1.0: math.nan, 2.0: 0.3})) == 2.0  # all-NaN level: skipped
    with pytest.raises(ValueError, match="no clean"):
        C.break_scale(_curve(0.8, his)[1:])
    agg = _curve(0.8, his) + _curve(0.8, {1.0: 0.2, 4.0: 0.1}, comp="pos")
    breaks = study.curve_breaks(agg, ("all", "pos"))
    assert breaks == {"p": {"all": 2.0, "pos": 1.0}}
    line = study.break_lines(agg, breaks)["p"]
    assert "all components breaks at 2x" in line and "pos alone breaks at 1x" in line
    assert "0.40" in line
    agg[0]["success_rate_lo"] = 0.0
    assert "not distinguishable from none" in study.break_lines(
        agg, study.curve_breaks(agg, ("all", "pos")))["p"]


def test_study_end_to_end_on_c(anchor_policy, tmp_path, capsys):
    """The study on a tiny policy: tables, figure, summary with the rule and the timings."""
    policy = anchor_policy
    state = TrainState(policy.params, make_optimizer(policy.cfg).init(policy.params),
                          jnp.int32(0), jnp.int32(1))
    save_policy(tmp_path / "pol" / "checkpoints", state, policy.norm, policy.cfg)
    from dexjax.configs import save_json

    save_json(ENV, tmp_path / "pol" / "task.json")
    assert study.main(["--policies", str(tmp_path / "pol"), "--out", str(tmp_path / "out"),
                       "--episodes", "2", "--scales", "0", "1", "--components", "all",
                       "rot"]) == 0
    from dexjax.results import read_csv

    agg = read_csv(tmp_path / "out" / "tables" / "curves.csv")
    assert [(r["component"], r["noise"], r["episodes"]) for r in agg] == [
        ("all", 0.0, 2), ("all", 1.0, 2), ("rot", 1.0, 2)]
    assert (tmp_path / "out" / "figures" / "noise_curves.png").stat().st_size > 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["break_rule"] == C.BREAK_RULE and set(summary["breaks"]["direct"]) == {
        "all", "rot"}
    assert summary["timings"]["direct"]["episodes"] == 6
    assert "Break rule" in capsys.readouterr().out
