"""Behaviour cloning: windows against a brute-force loop, the loss through the frozen decoder,
the loss falling on a tiny config (vmapped over seeds), fit == make_train, checkpoint resume and
the round trip of a trained policy."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_policy_model import TINY

from dexjax.data.containers import Demo
from dexjax.models.policy import ACTPolicy
from dexjax.models.vae import VAEConfig, decode_fn, encode_fn, init_params
from dexjax.train.policy_checkpoint import load_policy, save_policy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import gather_batch, make_normalizer, make_policy_data
from dexjax.train.policy_loop import (
    fit,
    fit_seeds,
    init_state,
    make_train,
    trained_from_result,
)
from dexjax.train.policy_loss import make_decoder, policy_loss

# chunk stats (in the chunk frame) and state stats differ, so the test tells them apart
A_MEAN, A_STD, S_MEAN, S_STD = 0.1, 0.7, -0.2, 1.3

VAE = VAEConfig(latent_dim=6, chunk_len=6, hidden=8, mlp=())
POLICY = dataclasses.replace(TINY, past_len=3, latent_dim=6)  # the model tests' tiny network


def make_demos(lengths=(20, 14), seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i, t in enumerate(lengths):
        s = np.linspace(0, 1, t)[:, None]
        a = np.sin(2 * np.pi * (s * rng.uniform(0.5, 1.5, 25) + rng.uniform(0, 1, 25)))
        obj = np.concatenate([0.05 * a[:, :3] + [0.4, 0, 0.05], np.tile([1.0, 0, 0, 0], (t, 1))], 1)
        out.append(Demo(a, a + 0.01, obj, 30.0, meta={"name": f"d{i}"}))
    return out


@pytest.fixture(scope="module")
def setup():
    demos = make_demos()
    vparams = init_params(VAE, jax.random.PRNGKey(1))
    norm = make_normalizer(np.full(25, A_MEAN), np.full(25, A_STD), np.full(25, S_MEAN),
                              np.full(25, S_STD), demos)
    return demos, vparams, norm, make_policy_data(demos, norm)


def _gram_schmidt(r6):
    """rot6d [.., 6] -> [.., 3, 3] (columns: normalised a1, a2 made orthogonal to it, cross)."""
    b1 = r6[..., :3] / np.linalg.norm(r6[..., :3], axis=-1, keepdims=True)
    a2 = r6[..., 3:] - np.sum(b1 * r6[..., 3:], axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def _relative(chunk, anchor):
    """Plain numpy: the wrist of chunk [N, 25] in the frame of anchor [25] (p_a, R_a):
    (R_a^T (p - p_a), R_a^T R); the hand joints unchanged."""
    ra = _gram_schmidt(anchor[19:25])
    out = np.array(chunk, np.float64)
    out[:, 16:19] = (chunk[:, 16:19] - anchor[16:19]) @ ra
    rr = ra.T[None] @ _gram_schmidt(chunk[:, 19:25])
    out[:, 19:25] = np.concatenate([rr[:, :, 0], rr[:, :, 1]], axis=-1)
    return out


def _object_features(pose, state):
    """Plain numpy: the policy's object input, the pose [7] and the object's position in the
    frame of the wrist of the state sensed with it, R_w^T (p_obj - p_wrist) [3]."""
    return np.concatenate([pose, (pose[:3] - state[16:19]) @ _gram_schmidt(state[19:25])])


def _estimated(states, commanded):
    """Plain numpy: commanded + the mean sensed-minus-commanded offset (joints, position) and
    R_cmd GS(mean(R_cmd^T R_sensed)) (rotation), for states/commanded [L, 25]."""
    out = np.array(commanded, np.float64)
    out[:, :19] += np.mean(states[:, :19] - commanded[:, :19], axis=0)
    r_cmd = _gram_schmidt(commanded[:, 19:25])
    rel = np.mean(np.swapaxes(r_cmd, 1, 2) @ _gram_schmidt(states[:, 19:25]), axis=0)
    rot = r_cmd @ _gram_schmidt(np.concatenate([rel[:, 0], rel[:, 1]]))[None]
    out[:, 19:25] = np.concatenate([rot[:, :, 0], rot[:, :, 1]], axis=-1)
    return out


@pytest.mark.parametrize("chunk_frame, state_source",
                         [("anchor", "sensed"), ("absolute", "sensed"), ("anchor", "estimate")])
def test_windows_against_brute_force(setup, chunk_frame, state_source):
    demos, _, norm, data = setup
    cfg = dataclasses.replace(POLICY, chunk_frame=chunk_frame, state_source=state_source)
    L, n, N = cfg.past_len, cfg.shift, cfg.chunk_len
    widx = np.arange(data.num_windows)
    batch = gather_batch(data, cfg, jnp.asarray(widx))
    w = 0
    for d in demos:
        T = d.num_frames
        for t in range(T):  # windows whose latest state is t = 0 .. T-1
            frames = [max(t - L + 1 + i, 0) for i in range(L)]
            states = np.array([d.robot_state[f] for f in frames])
            if state_source == "estimate":  # state f follows action f - 1 (the start: action 0)
                states = _estimated(states, np.array([d.actions[max(f - 1, 0)] for f in frames]))
            pad = [t - L + 1 + i < 0 for i in range(L)]
            target = np.array([d.actions[min(max(t - L + n + j, 0), T - 1)] for j in range(N)])
            if chunk_frame == "anchor":
                # relative to the state just before the chunk's first action: frame t - L + n,
                # i.e. buffer index n - 1 (clipped into the demo like the states)
                target = _relative(target, states[n - 1])
            tpad = [not 0 <= t - L + n + j < T for j in range(N)]
            np.testing.assert_allclose(batch.states[w], (states - S_MEAN) / S_STD, atol=1e-5)
            np.testing.assert_array_equal(batch.state_pad[w], pad)
            np.testing.assert_allclose(batch.target[w], (target - A_MEAN) / A_STD, atol=1e-5)
            np.testing.assert_array_equal(batch.target_pad[w], tpad)
            feat = _object_features(d.object_pose[t], states[-1])
            obj = (feat - np.asarray(norm.object_mean)) / np.asarray(norm.object_std)
            np.testing.assert_allclose(batch.object_pose[w], obj, atol=1e-5)
            w += 1
    assert w == data.num_windows
    allobj = np.concatenate([_object_features(d.object_pose[t], d.robot_state[t])[None]
                             for d in demos for t in range(d.num_frames)])
    np.testing.assert_allclose(norm.object_mean, allobj.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.object_std, np.maximum(allobj.std(0), 1e-2), rtol=1e-5)


def test_bad_demos():
    d = make_demos((5,))[0]
    norm = make_normalizer(np.zeros(25), np.ones(25), np.zeros(25), np.ones(25), [d])
    bad = Demo(d.actions, d.robot_state * np.nan, d.object_pose, 30.0)
    with pytest.raises(ValueError, match="robot_state has NaN"):
        make_policy_data([bad], norm)
    with pytest.raises(ValueError, match="expected >= 2"):
        make_policy_data([Demo(d.actions[:1], d.robot_state[:1], d.object_pose[:1], 30.0)], norm)
    with pytest.raises(ValueError, match="no demos"):
        make_policy_data([], norm)


def test_latent_loss_goes_through_the_frozen_decoder(setup):
    _, vparams, _, data = setup
    cfg = PolicyTrainConfig(policy=POLICY)
    params = init_state(cfg, jax.random.PRNGKey(0)).params
    batch = gather_batch(data, POLICY, jnp.arange(8))
    decode = make_decoder(VAE, vparams)
    loss, _ = jax.jit(
        lambda p: policy_loss(p, cfg, decode, batch, jax.random.PRNGKey(0), train=False)
    )(params)
    z, _ = ACTPolicy(POLICY).apply(
        {"params": params}, batch.states, batch.object_pose, batch.state_pad
    )
    sq = (np.asarray(decode_fn(vparams, VAE)(z)) - np.asarray(batch.target)) ** 2
    ref = np.mean(sq)
    assert float(loss) == pytest.approx(ref, rel=1e-5)
    # with per-dimension weights c [A]: mean over batch, frames and dims of c_a * err^2
    c = jnp.asarray(np.random.default_rng(0).uniform(0.1, 3.0, 25), jnp.float32)
    wloss, _ = jax.jit(
        lambda p: policy_loss(p, cfg, decode, batch, jax.random.PRNGKey(0), False, c)
    )(params)
    assert float(wloss) == pytest.approx(np.mean(np.asarray(c) * sq), rel=1e-5)
    # the decoder's floor on the demos (dexjax.evaluate.cover, which replaced vae_floor) is
    # measured on exactly the policy's target chunks (every window whose target lies inside its
    # demo), and its encoder figure is the reconstruction decode(encode_mean(tau)) of each
    from dexjax.evaluate import cover
    from dexjax.train.vae_checkpoint import TrainedVAE

    sensed = dataclasses.replace(POLICY, state_source="sensed")  # the floor anchors on states
    tb = gather_batch(data, sensed, jnp.arange(data.num_windows))
    tau = np.asarray(tb.target)[~np.asarray(tb.target_pad).any(1)]
    vae = TrainedVAE(VAE, vparams, jnp.full(25, A_MEAN), jnp.full(25, A_STD),
                     jnp.full(25, S_MEAN), jnp.full(25, S_STD))
    chunks = cover.demo_chunks(setup[0], VAE.chunk_len, VAE.chunk_frame)  # physical
    np.testing.assert_allclose((chunks - A_MEAN) / A_STD, tau, atol=1e-5)
    _, z0 = cover.best_latents(vae, jnp.asarray(chunks), steps=1)
    rec_cover = (np.asarray(cover.decode_chunks(vae, z0)) - A_MEAN) / A_STD
    mean, _, _ = jax.jit(encode_fn(vparams, VAE))(jnp.asarray(tau))
    rec = jax.jit(decode_fn(vparams, VAE))(mean)
    assert float(np.mean((rec_cover - tau) ** 2)) == pytest.approx(
        float(np.mean((np.asarray(rec) - tau) ** 2)), rel=1e-5
    )
    # the decoder is frozen: no gradient reaches its params even when asked for
    g = jax.jit(
        jax.grad(
            lambda vp: policy_loss(
                params, cfg, make_decoder(VAE, vp), batch, jax.random.PRNGKey(0), train=False
            )[0]
        )
    )(vparams)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g))


def linear_decoder(latent_dim, chunk_len, seed=0):
    """A stand-in for the VAE decoder: a fixed random full-rank linear map z -> tau."""
    w = jax.random.normal(jax.random.PRNGKey(seed), (latent_dim, chunk_len * 25)) / latent_dim**0.5
    return lambda z: (z @ w).reshape(z.shape[0], chunk_len, 25)


@pytest.mark.parametrize("head", ["latent", pytest.param("direct", marks=pytest.mark.slow)])
def test_loss_falls_vmapped_over_seeds(setup, head):
    data = setup[3]
    d = POLICY.chunk_len * 25  # a latent as large as the chunk: every target is reachable
    cfg = PolicyTrainConfig(
        policy=dataclasses.replace(POLICY, head=head, latent_dim=d),
        epochs=12,
        batch_size=16,
        lr=3e-3,
        eval_every=4,
    )
    decode = linear_decoder(d, POLICY.chunk_len) if head == "latent" else None
    res = jax.jit(jax.vmap(make_train(cfg, data, decode)))(
        jax.random.split(jax.random.PRNGKey(0), 2)
    )
    losses = np.asarray(res.losses)
    assert losses.shape == (2, 12)
    assert np.all(losses[:, -1] < 0.5 * losses[:, 0]), losses
    assert not np.allclose(losses[0], losses[1])  # the seeds differ
    snap = jax.tree.leaves(res.snapshots)[0]
    assert snap.shape[:2] == (2, 3)
    last = trained_from_result(cfg, res, setup[2], snapshot=2, seed_index=1)
    for a, b in zip(jax.tree.leaves(last.params), jax.tree.leaves(res.state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[1])


def test_fit_matches_make_train_and_resumes(setup, tmp_path):
    _, vparams, norm, data = setup
    cfg = PolicyTrainConfig(
        policy=dataclasses.replace(POLICY, head="direct"),
        epochs=6,
        batch_size=16,
        lr=3e-3,
        seed=3,
        eval_every=3,
        checkpoint_every=3,
    )
    ref = jax.jit(make_train(cfg, data, None))(jax.random.PRNGKey(3))
    calls = []
    short = dataclasses.replace(cfg, epochs=3)

    def fit_ck(c):
        return fit(c, data, norm, VAE, vparams, ckpt_dir=tmp_path / "ck",
                      eval_fn=lambda pol, e: calls.append(e) or {"score": float(e)}, log=None)

    fit_ck(short)
    out = fit_ck(cfg)
    assert calls == [3, 6]
    assert [r["epoch"] for r in out.evals] == [3, 6]
    np.testing.assert_allclose(out.losses, np.asarray(ref.losses), rtol=1e-4)
    assert out.losses[-1] < 0.7 * out.losses[0]  # the direct head's loss falls
    loaded = load_policy(tmp_path / "ck")
    assert loaded.cfg == cfg
    # (fit and make_train agree to float rounding: losses above; Adam makes near-zero-gradient
    # params differ by ~lr, so the checkpoint is compared with fit's own params)
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(out.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert loaded.decode is None  # the direct head keeps no VAE
    np.testing.assert_allclose(np.asarray(loaded.norm.object_std), np.asarray(norm.object_std))
    with pytest.raises(ValueError, match="differs"):
        fit(
            dataclasses.replace(cfg, lr=5e-3),
            data,
            norm,
            VAE,
            vparams,
            ckpt_dir=tmp_path / "ck",
            log=None,
        )


def test_seeds_trained_together_equal_each_alone_and_resume_at_a_common_epoch(setup, tmp_path):
    """fit_seeds over seeds (3, 5) against make_train of each seed alone (the reference: separate
    runs); then a run stopped while saving its seeds (seed 5's newest checkpoint removed, so
    seed 3 is one checkpoint ahead) resumes both at the epoch they share and ends as an
    uninterrupted one."""
    import shutil

    _, vparams, norm, data = setup
    cfg = PolicyTrainConfig(policy=dataclasses.replace(POLICY, head="direct"), epochs=4,
                            batch_size=16, lr=3e-3, checkpoint_every=1)
    dirs = [tmp_path / "s3", tmp_path / "s5"]
    whole = fit_seeds(cfg, data, norm, VAE, vparams, (3, 5), log=None)
    for seed, res in zip((3, 5), whole):
        ref = jax.jit(make_train(dataclasses.replace(cfg, seed=seed), data, None))(
            jax.random.PRNGKey(seed))
        np.testing.assert_allclose(res.losses, np.asarray(ref.losses), rtol=1e-4)
        assert res.policy.cfg.seed == seed
    assert not np.allclose(whole[0].losses, whole[1].losses)
    fit_seeds(dataclasses.replace(cfg, epochs=3), data, norm, VAE, vparams, (3, 5), dirs,
              log=None)
    shutil.rmtree(dirs[1] / "3")  # seed 5 keeps epochs 1-2, seed 3 epochs 2-3
    logs = []
    resumed = fit_seeds(cfg, data, norm, VAE, vparams, (3, 5), dirs, log=logs.append)
    assert any("at epoch 2" in line for line in logs), logs
    for a, b in zip(resumed, whole):
        np.testing.assert_allclose(a.losses, b.losses, rtol=1e-5)
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    for seed, d in zip((3, 5), dirs):
        assert load_policy(d).cfg == dataclasses.replace(cfg, seed=seed)
    with pytest.raises(ValueError, match="some seeds of this run have checkpoints and some none"):
        fit_seeds(cfg, data, norm, VAE, vparams, (3, 7), [dirs[0], tmp_path / "s7"], log=None)
    with pytest.raises(ValueError, match="all distinct"):
        fit_seeds(cfg, data, norm, VAE, vparams, (3, 3), log=None)
    with pytest.raises(ValueError, match="2 entries for 1 seeds"):
        fit_seeds(cfg, data, norm, VAE, vparams, (3,), dirs, log=None)


def test_latent_checkpoint_round_trip(setup, tmp_path):
    _, vparams, norm, _ = setup
    cfg = PolicyTrainConfig(policy=POLICY, epochs=1)
    state = init_state(cfg, jax.random.PRNGKey(0)).replace(epoch=jnp.int32(1))
    save_policy(tmp_path, state, norm, cfg, VAE, vparams, losses=[0.5])
    loaded = load_policy(tmp_path)
    assert loaded.cfg == cfg and loaded.vae_config == VAE
    z = jnp.ones((2, VAE.latent_dim))
    np.testing.assert_allclose(
        np.asarray(loaded.decode(z)), np.asarray(decode_fn(vparams, VAE)(z)), atol=1e-6
    )
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_vae_mismatch():
    data_norm = make_normalizer(np.zeros(25), np.ones(25), np.zeros(25), np.ones(25),
                                   make_demos((5,)))
    data = make_policy_data(make_demos((5,)), data_norm)
    cfg = PolicyTrainConfig(policy=dataclasses.replace(POLICY, latent_dim=4))
    with pytest.raises(ValueError, match="does not match"):
        fit(cfg, data, data_norm, VAE, None, log=None)
    with pytest.raises(ValueError, match="latent head needs a VAE"):
        fit(cfg, data, data_norm, None, None, log=None)


def test_latent_head_with_the_anchor_offset(setup):
    """PolicyConfig.anchor_offset: the latent head predicts z and 6 more numbers; a zero offset
    decodes as the plain decoder does (its rotation made a proper rot6d), a pure move shifts every decoded wrist position by
    exactly 1 cm per unit (physical units) and leaves joints and rotations; only the latent
    head in the anchor frame uses it."""
    _, vparams, norm, data = setup
    pc = dataclasses.replace(POLICY, anchor_offset=True)
    params = init_state(PolicyTrainConfig(policy=pc), jax.random.PRNGKey(0)).params
    batch = gather_batch(data, pc, jnp.arange(4))
    pred, _ = ACTPolicy(pc).apply({"params": params}, batch.states, batch.object_pose,
                                  batch.state_pad)
    assert pred.shape == (4, VAE.latent_dim + 6)
    decode = make_decoder(VAE, vparams, pc, norm)
    z = jax.random.normal(jax.random.PRNGKey(1), (4, VAE.latent_dim))
    plain = np.asarray(decode_fn(vparams, VAE)(z))
    zero = np.asarray(norm.actions_back(decode(jnp.concatenate([z, jnp.zeros((4, 6))], -1))))
    base = np.asarray(norm.actions_back(jnp.asarray(plain)))
    np.testing.assert_allclose(zero[..., :19], base[..., :19], atol=1e-5)
    # the rotation comes out as a proper rot6d: Gram-Schmidt of the decoder's two columns
    a, b = base[..., 19:22], base[..., 22:25]
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(a * b, -1, keepdims=True) * a
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    np.testing.assert_allclose(zero[..., 19:], np.concatenate([a, b], -1), atol=1e-5)
    move = jnp.concatenate([z, jnp.tile(jnp.array([1.0, -2.0, 0.5, 0, 0, 0]), (4, 1))], -1)
    moved = np.asarray(norm.actions_back(decode(move)))
    np.testing.assert_allclose(moved[..., 16:19] - base[..., 16:19],
                               np.broadcast_to([0.01, -0.02, 0.005], base[..., 16:19].shape),
                               atol=1e-5)
    np.testing.assert_allclose(moved[..., :16], base[..., :16], atol=1e-5)
    np.testing.assert_allclose(moved[..., 19:], zero[..., 19:], atol=1e-5)
    for no_offset in (dataclasses.replace(pc, chunk_frame="absolute"),
                      dataclasses.replace(pc, head="direct"), dataclasses.replace(pc, anchor_offset=False)):
        assert no_offset.latent_output_dim == VAE.latent_dim
        assert make_decoder(VAE, vparams, no_offset, norm)(z).shape == plain.shape
    with pytest.raises(ValueError, match="Normalizer"):
        make_decoder(VAE, vparams, pc, None)


def test_policy_training_stops_on_a_non_finite_loss(setup, tmp_path, monkeypatch):
    """Issue 26 H6: an epoch whose loss is NaN for one seed (here made so by a stand-in epoch
    on stand-in params, which keeps the test fast) stops the run, naming the seed and the epoch,
    before that epoch is evaluated or saved: the checkpoints stay at the epoch before."""
    from dexjax.train import policy_loop
    from dexjax.train.policy_checkpoint import TrainState

    def small_state(cfg, key, total_steps=None):
        w = jax.random.normal(key, (3,))
        return TrainState(params={"w": w}, opt_state={"m": jnp.zeros(3)},
                          step=jnp.zeros((), jnp.int32), epoch=jnp.zeros((), jnp.int32), ema=None)

    def nan_from_epoch_3(cfg, decode, posterior=None):
        def epochs(state, data, run_key, length):
            e = state.epoch + 1
            loss = jnp.where((e >= 3) & (run_key[0] == jax.random.split(
                jax.random.PRNGKey(5))[1][0]), jnp.nan, 1.0)
            return state.replace(epoch=state.epoch + length), jnp.full((length,), loss)
        return epochs

    monkeypatch.setattr(policy_loop, "make_epochs", nan_from_epoch_3)
    monkeypatch.setattr(policy_loop, "init_state", small_state)
    _, vparams, norm, data = setup
    cfg = PolicyTrainConfig(policy=dataclasses.replace(POLICY, head="direct"), epochs=5,
                            batch_size=16, eval_every=1, checkpoint_every=1)
    dirs = [tmp_path / "s3", tmp_path / "s5"]
    evaluated = []
    with pytest.raises(FloatingPointError, match=r"loss is \{5: nan\} \(seed: loss\) at epoch 3; "
                                                 r"expected finite"):
        fit_seeds(cfg, data, norm, VAE, vparams, (3, 5), dirs, log=None,
                  eval_fns=[lambda p, e: evaluated.append(e) or {}] * 2)
    assert evaluated == [1, 1, 2, 2]
    for d in dirs:
        assert sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) == [1, 2]
