"""ACT's recipe in the policy trainer: "act" epochs (one window per demo, the partial batch masked),
the cosine lr schedule, the EMA of the params (and its exact resume), the stacked evaluation hook
of fit_seeds, the paper's 7-D object input, and configs saved before these fields existed."""

import dataclasses
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from test_policy_train import POLICY, make_demos

from dexjax import schema as S
from dexjax.configs import from_dict, to_dict
from dexjax.evaluate.backends import make_plan_fn
from dexjax.models.policy import PolicyConfig
from dexjax.train import policy_loop
from dexjax.train.checkpoint import Checkpointer
from dexjax.train.policy_checkpoint import TrainedPolicy, load_policy, restore_state
from dexjax.train.policy_config import (
    PolicyTrainConfig,
    act_recipe,
    progress_columns,
    samples_per_epoch,
    steps_per_epoch,
)
from dexjax.train.policy_data import (
    epoch_windows,
    gather_batch,
    make_normalizer,
    make_policy_data,
)
from dexjax.train.policy_loop import fit, fit_seeds, init_state, make_epoch, make_train
from dexjax.train.policy_loss import policy_loss
from dexjax.train.policy_optim import ema_update, learning_rate
from dexjax.train.policy_seeds import stacked_rows

LENGTHS = (20, 14, 9)  # three demos: "act" epochs at batch 2 are 2 steps, the last one partial
DIRECT = dataclasses.replace(POLICY, head="direct")
init = jax.jit(init_state, static_argnums=(0, 2))  # eager init is slow on a busy CPU
gather = jax.jit(gather_batch, static_argnums=1)


@pytest.fixture(scope="module")
def data3():
    demos = make_demos(LENGTHS)
    norm = make_normalizer(np.zeros(25), np.ones(25), np.zeros(25), np.ones(25), demos)
    return norm, make_policy_data(demos, norm)


def act_cfg(**changes):
    base = {"policy": DIRECT, "epochs": 2, "batch_size": 2, "lr": 3e-3, "epoch_unit": "act"}
    return PolicyTrainConfig(**{**base, **changes})


def test_epoch_arithmetic():
    act = PolicyTrainConfig(batch_size=8, epoch_unit="act")
    assert steps_per_epoch(act, 5000, 15) == 2 and samples_per_epoch(act, 5000, 15) == 15
    assert steps_per_epoch(act, 5000, 16) == 2 and steps_per_epoch(act, 5000, 17) == 3
    assert steps_per_epoch(act, 50, 3) == 1 and samples_per_epoch(act, 50, 3) == 3  # B capped
    win = PolicyTrainConfig(batch_size=64)
    assert steps_per_epoch(win, 5000, 15) == 78 and samples_per_epoch(win, 5000, 15) == 4992
    # 1,200 ACT epochs of 15 demos: 18,000 windows, 2,400 steps (the partial batch kept)
    assert progress_columns(act, 1200, 5000, 15) == {S.EPOCH_UNIT: "act", S.STEPS: 2400,
                                                     S.SAMPLES: 18000}


def test_act_epochs_draw_one_window_per_demo_and_step_ceil_demos_over_batch(data3, monkeypatch):
    _, data = data3
    demo_of = np.repeat(np.arange(len(LENGTHS)), LENGTHS)  # window index -> its demo
    cfg = act_cfg(epochs=3)
    drawn = []
    real_draw = policy_loop.epoch_windows

    def recording(c, d, key):  # the trainer's own draw, its values recorded from inside jit
        widx, valid = real_draw(c, d, key)
        jax.debug.callback(lambda w, v: drawn.append((np.asarray(w), np.asarray(v))), widx, valid)
        return widx, valid

    monkeypatch.setattr(policy_loop, "epoch_windows", recording)
    res = jax.jit(make_train(cfg, data, None))(jax.random.PRNGKey(0))
    assert int(res.state.step) == 3 * steps_per_epoch(cfg, data.num_windows, 3) == 6
    assert np.all(np.isfinite(np.asarray(res.losses)))
    assert len(drawn) == 3
    for widx, valid in drawn:
        assert widx.shape == valid.shape == (2, 2) and valid.sum() == 3 and not valid[1, 1]
        assert sorted(demo_of[widx[valid]]) == [0, 1, 2]  # one window of each demo
    # the anchor frame is uniform within each demo (chi-square over 600 draws)
    draws = jax.jit(jax.vmap(lambda k: epoch_windows(cfg, data, k)))
    widx, valid = (np.asarray(x) for x in draws(jax.random.split(jax.random.PRNGKey(1), 600)))
    w = widx[valid]
    starts = np.concatenate([[0], np.cumsum(LENGTHS)])
    for i, t in enumerate(LENGTHS):
        c = np.bincount(w[demo_of[w] == i] - starts[i], minlength=t)
        assert c.sum() == 600 and len(c) == t and stats.chisquare(c).pvalue > 1e-3


def test_masked_rows_count_for_nothing(data3):
    """The loss (and its gradient) of a batch padded with masked rows equals that of the real
    rows alone, computed on the unpadded batch (padded target frames left out too, so both
    weights multiply)."""
    _, data = data3
    cfg = act_cfg(loss_on_padding=False)
    params = init(cfg, jax.random.PRNGKey(0)).params
    padded = gather(data, cfg.policy, jnp.array([3, 17, 40, 0, 0]))
    alone = gather(data, cfg.policy, jnp.array([3, 17, 40]))
    valid = jnp.array([True, True, True, False, False])
    key = jax.random.PRNGKey(2)
    f = jax.jit(lambda b, v: jax.value_and_grad(lambda p: policy_loss(p, cfg, None, b, key, False,
                                                                      None, v)[0])(params))
    (lp, gp), (la, ga) = f(padded, valid), f(alone, None)
    assert float(lp) == pytest.approx(float(la), rel=1e-6)
    for x, y in zip(jax.tree.leaves(gp), jax.tree.leaves(ga)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)
    every_row = jnp.ones(5, bool)  # the padding would count
    assert float(f(padded, every_row)[0]) != pytest.approx(float(la), rel=1e-6)


def test_cosine_schedule_against_the_closed_form():
    cfg = PolicyTrainConfig(lr=2e-3, lr_schedule="cosine", warmup_steps=10, end_lr_frac=0.1)
    total = 110
    lr = learning_rate(cfg, total)
    closed = lambda s: (2e-3 * s / 10 if s < 10 else
                        2e-4 + (2e-3 - 2e-4) * 0.5 * (1 + math.cos(math.pi * (s - 10) / 100)))
    for s in (0, 5, 10, 35, 60, 109, 110):
        assert float(lr(s)) == pytest.approx(closed(s), rel=1e-5, abs=1e-12), s
    assert float(lr(0)) == 0 and float(lr(10)) == pytest.approx(2e-3)
    assert float(lr(110)) == pytest.approx(2e-4)
    no_warmup = learning_rate(dataclasses.replace(cfg, warmup_steps=0), total)
    assert float(no_warmup(0)) == pytest.approx(2e-3)
    assert learning_rate(PolicyTrainConfig(lr=2e-3), None) == 2e-3
    with pytest.raises(ValueError, match="total_steps"):
        learning_rate(cfg, None)
    with pytest.raises(ValueError, match="warmup_steps=10"):
        learning_rate(cfg, 10)


def test_ema_is_the_closed_form_recurrence(data3):
    d = 0.8
    rng = np.random.default_rng(0)
    seq = rng.normal(size=(6, 3, 2))  # p_0 (the start), then the params after steps 1..5
    ema = {"w": jnp.asarray(seq[0])}
    for p in seq[1:]:
        ema = ema_update(ema, {"w": jnp.asarray(p)}, d)
    k = len(seq) - 1
    closed = d**k * seq[0] + (1 - d) * sum(d ** (k - j) * seq[j] for j in range(1, k + 1))
    np.testing.assert_allclose(np.asarray(ema["w"]), closed, rtol=1e-5)
    assert ema_update(None, {"w": jnp.ones(2)}, d) is None
    # in training: one step per epoch (3 demos, batch 4), the EMA of the params after each step
    _, data = data3
    cfg = act_cfg(batch_size=4, ema_decay=d)
    epoch = jax.jit(make_epoch(cfg, None))
    state = init(cfg, jax.random.PRNGKey(0))
    flat = lambda tree: np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)])
    params, ref = [flat(state.params)], flat(state.params)
    for e in range(3):
        state, _ = epoch(state, data, jax.random.PRNGKey(e))
        params.append(flat(state.params))
        ref = d * ref + (1 - d) * params[-1]
    assert int(state.step) == 3
    np.testing.assert_allclose(flat(state.ema), ref, rtol=1e-5, atol=1e-7)
    assert not np.allclose(flat(state.ema), params[-1])


def test_ema_cosine_act_run_resumes_exactly_and_loads_the_ema(data3, tmp_path):
    norm, data = data3
    cfg = act_cfg(epochs=4, checkpoint_every=2, ema_decay=0.9, lr_schedule="cosine",
                  warmup_steps=2, seed=1)
    whole = fit(cfg, data, norm, log=None)
    fit(cfg, data, norm, ckpt_dir=tmp_path, log=None)
    shutil.rmtree(tmp_path / "4")  # stopped after epoch 2's checkpoint
    logs = []
    resumed = fit(cfg, data, norm, ckpt_dir=tmp_path, log=logs.append)
    assert any("at epoch 2" in line for line in logs), logs
    for a, b in ((resumed.params, whole.params), (resumed.policy.params, whole.policy.params)):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    np.testing.assert_allclose(resumed.losses, whole.losses, rtol=1e-5)
    loaded = load_policy(tmp_path)
    for x, y in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(whole.policy.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    assert not all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(whole.params),
                                                     jax.tree.leaves(whole.policy.params)))
    with pytest.raises(ValueError, match="epochs"):  # a cosine run's horizon is its epochs
        fit(dataclasses.replace(cfg, epochs=6), data, norm, ckpt_dir=tmp_path, log=None)


def test_eval_stacked_gets_each_seeds_params_stacked(data3):
    norm, data = data3
    cfg = act_cfg(eval_every=1, ema_decay=0.5)
    seen, per_seed = [], []

    def stacked(policy, epoch):
        seen.append((epoch, policy))
        return [{"score": float(epoch) + i} for i in range(2)]

    res = fit_seeds(cfg, data, norm, seeds=(3, 5), eval_stacked=stacked, log=None)
    ref = fit_seeds(cfg, data, norm, seeds=(3, 5), log=None,
                    eval_fns=[lambda p, e, i=i: per_seed.append((i, e, p.params)) or {}
                              for i in range(2)])
    assert [e for e, _ in seen] == [1, 2]
    for e, policy in seen:
        assert isinstance(policy, TrainedPolicy) and policy.cfg == cfg
        for i, e2, params in per_seed:
            if e2 == e:  # seed i's slice is seed i's (EMA) params at that epoch
                for x, y in zip(jax.tree.leaves(policy.params), jax.tree.leaves(params)):
                    assert x.shape == (2, *y.shape)
                    np.testing.assert_allclose(np.asarray(x[i]), np.asarray(y), atol=1e-6)
    for i, r in enumerate(res):
        assert r.evals == [{S.EPOCH: 1, "score": 1.0 + i}, {S.EPOCH: 2, "score": 2.0 + i}]
        for x, y in zip(jax.tree.leaves(r.policy.params), jax.tree.leaves(ref[i].policy.params)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    with pytest.raises(ValueError, match="both eval_fns and eval_stacked"):
        fit_seeds(cfg, data, norm, seeds=(3, 5), eval_fns=[None, None], eval_stacked=stacked)
    with pytest.raises(ValueError, match="returned 1 rows at epoch 4 for 2 seeds"):
        stacked_rows(lambda p, e: [{}], seen[0][1], 4, 2)


def test_pose_object_input_has_seven_columns_and_plans():
    demos = make_demos((12, 9))
    pc = dataclasses.replace(DIRECT, object_input="pose")
    assert pc.object_dim == 7 and DIRECT.object_dim == 10
    norm = make_normalizer(np.zeros(25), np.ones(25), np.zeros(25), np.ones(25), demos, "pose")
    data = make_policy_data(demos, norm)
    batch = gather(data, pc, jnp.array([0, 5, 13]))
    poses = np.concatenate([d.object_pose for d in demos])[[0, 5, 13]]
    ref = (poses - np.concatenate([d.object_pose for d in demos]).mean(0)) / np.maximum(
        np.concatenate([d.object_pose for d in demos]).std(0), 1e-2)
    np.testing.assert_allclose(np.asarray(batch.object_pose), ref, atol=1e-5)
    cfg = PolicyTrainConfig(policy=pc)
    policy = TrainedPolicy(cfg, init(cfg, jax.random.PRNGKey(0)).params, norm)
    d = demos[0]
    tau = jax.jit(make_plan_fn(policy))(jnp.asarray(d.robot_state[:pc.past_len]),
                                        jnp.asarray(d.object_pose[pc.past_len - 1]),
                                        jnp.zeros(pc.past_len, bool))
    assert tau.shape == (pc.chunk_len, 25) and np.all(np.isfinite(np.asarray(tau)))


def test_configs_saved_before_the_new_fields_load_and_resume(data3, tmp_path):
    """A checkpoint whose config has object_dim (then a field) and none of epoch_unit,
    lr_schedule, warmup_steps, end_lr_frac, ema_decay, object_input: it loads and resumes."""
    norm, _ = data3
    cfg = PolicyTrainConfig(policy=DIRECT, epochs=1, batch_size=16)
    old = to_dict(cfg)
    for k in ("epoch_unit", "lr_schedule", "warmup_steps", "end_lr_frac", "ema_decay"):
        del old[k]
    del old["policy"]["object_input"]
    old["policy"]["object_dim"] = 10
    assert from_dict(PolicyTrainConfig, old) == cfg
    with pytest.raises(ValueError, match="object_dim=7 disagrees"):
        from_dict(PolicyConfig, {**old["policy"], "object_dim": 7})
    state = init(cfg, jax.random.PRNGKey(0)).replace(epoch=jnp.int32(1))
    items = {"params": state.params, "opt_state": state.opt_state,
             "extra": {"step": state.step, "epoch": state.epoch, "norm": norm}}
    Checkpointer(tmp_path).save(1, items, {"kind": "policy", "config": {"train": old, "vae": None},
                                           "losses": [0.5], "evals": []})
    loaded = load_policy(tmp_path)
    assert loaded.cfg == cfg
    resumed, losses, _ = restore_state(tmp_path, dataclasses.replace(cfg, epochs=3),
                                       init(cfg, jax.random.PRNGKey(1)))
    assert losses == [0.5] and int(resumed.epoch) == 1 and resumed.ema is None
    for x, y in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_act_recipe_and_paper_sizes():
    cfg = PolicyTrainConfig(policy=dataclasses.replace(POLICY, past_len=5), epochs=1200)
    act = act_recipe(cfg)
    assert (act.lr, act.weight_decay, act.batch_size, act.epoch_unit, act.epochs) == (
        1e-5, 1e-4, 8, "act", 1200)
    p = act.policy
    assert (p.d_model, p.heads, p.enc_layers, p.dec_layers, p.ff, p.dropout) == (
        512, 8, 4, 1, 3200, 0.1)
    assert (p.past_len, p.chunk_len, p.latent_dim) == (5, POLICY.chunk_len, POLICY.latent_dim)
    assert PolicyConfig.paper(head="direct").head == "direct"


@pytest.mark.parametrize("field, value", [("epoch_unit", "episodes"), ("lr_schedule", "linear"),
                                          ("ema_decay", 1.0), ("ema_decay", -0.1),
                                          ("warmup_steps", -1), ("end_lr_frac", 2.0)])
def test_bad_recipe_fields(field, value):
    with pytest.raises(ValueError, match=rf"PolicyTrainConfig\.{field} .*{value!r}"):
        PolicyTrainConfig(**{field: value})
    with pytest.raises(ValueError, match="PolicyConfig.object_input is 'reach'"):
        PolicyConfig(object_input="reach")


def test_train_policies_writes_steps_and_samples_and_threads_the_object_input(tmp_path):
    from test_policy_train import VAE

    from dexjax.models.vae import init_params
    from dexjax.results import read_csv
    from dexjax.train.policy_loop import train_policies
    from dexjax.train.vae_checkpoint import TrainedVAE

    zeros, ones = jnp.zeros(25), jnp.ones(25)
    vae = TrainedVAE(VAE, init_params(VAE, jax.random.PRNGKey(1)), zeros, ones, zeros, ones)
    cfg = act_cfg(policy=dataclasses.replace(DIRECT, object_input="pose"))
    (res,) = train_policies(cfg, make_demos(LENGTHS), vae, (0,), [tmp_path], log=None)
    assert res.policy.norm.object_mean.shape == (7,)
    rows = read_csv(tmp_path / "tables" / f"{S.POLICY_LOSS_TABLE.name}.csv")
    assert [(int(r[S.EPOCH]), int(r[S.STEPS]), int(r[S.SAMPLES])) for r in rows] == [
        (1, 2, 3), (2, 4, 6)]
