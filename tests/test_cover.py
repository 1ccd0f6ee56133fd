"""dexjax.evaluate.cover: the best-z search recovers a chunk made from a known latent; the floor's
errors are physical; the decoded replay executes exactly what Algorithm 1 would."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import schema as S
from dexjax.evaluate import cover
from dexjax.models.policy import PolicyConfig
from dexjax.models.vae import VAEConfig, decode_fn, init_params
from dexjax.train.vae_checkpoint import TrainedVAE

CFG = VAEConfig(latent_dim=4, chunk_len=6, hidden=32, mlp=(32,))


def tiny_vae() -> TrainedVAE:
    params = init_params(CFG, jax.random.PRNGKey(3))
    mean = jnp.concatenate([jnp.full(16, 0.5), jnp.zeros(3), jnp.array([1.0, 0, 0, 0, 1, 0])])
    std = jnp.concatenate([jnp.full(16, 0.4), jnp.full(3, 0.02), jnp.full(6, 0.1)])
    return TrainedVAE(CFG, params, mean, std, jnp.zeros(25), jnp.ones(25))


def test_best_z_recovers_a_chunk_decoded_from_a_known_z():
    vae = tiny_vae()
    z_true = jax.random.normal(jax.random.PRNGKey(1), (16, CFG.latent_dim))
    chunks = cover.decode_chunks(vae, z_true)  # physical units, exactly expressible
    z, z0 = cover.best_latents(vae, chunks, steps=800, lr=0.05)
    err = cover.chunk_errors(chunks, cover.decode_chunks(vae, z))
    err0 = cover.chunk_errors(chunks, cover.decode_chunks(vae, z0))
    # the search reaches the chunk (the encoder of an untrained VAE does not)
    assert np.median(err["joint_rad"]) < 2e-3
    assert np.median(err["wrist_mm"]) < 0.2
    assert np.median(err0["joint_rad"]) > 10 * np.median(err["joint_rad"])
    # and the decoded chunk of the found z equals the one of the true z, independently decoded
    x_true = decode_fn(vae.params, CFG)(z_true)
    x_found = decode_fn(vae.params, CFG)(z)
    assert float(jnp.median(jnp.abs(x_true - x_found))) < 5e-3


def test_chunk_errors_are_physical():
    truth = np.zeros((1, 2, 25), np.float32)
    truth[..., 19] = truth[..., 23] = 1.0  # identity rotations
    dec = truth.copy()
    dec[..., 16] += 0.003  # 3 mm
    dec[..., :16] += 0.02  # 0.02 rad on every joint
    err = cover.chunk_errors(truth, dec)
    assert err["wrist_mm"][0] == pytest.approx(3.0, rel=1e-4)
    assert err["joint_rad"][0] == pytest.approx(0.02, rel=1e-4)
    assert err["rot_deg"][0] == pytest.approx(0.0, abs=1e-2)


class RecordingEnv:
    """A stand-in env that records the actions it is given; its sensed state is the last action
    shifted by 1 cm in x (so the anchor used is visible)."""

    def __init__(self, start):
        self.state, self.actions = np.asarray(start, float), []

    def reset(self, seed, cube_pos=None, start=None):
        self.state, self.actions = np.asarray(start, float), []

    def observe(self):
        return self.state.copy(), np.zeros(7)

    def measure(self):
        return self.state.copy(), np.zeros(7)

    def step(self, a):
        self.actions.append(np.asarray(a))
        self.state = np.asarray(a, float).copy()
        self.state[16] += 0.01

    def metrics(self):
        return {S.LIFTED: True, S.NAN: False, S.FINAL_DIST: 0.0, S.SUCCESS: True}


def test_replay_executes_the_demo_whatever_the_sensed_offset(monkeypatch):
    """With a decoder that expresses every chunk exactly (z = the chunk itself), the replay
    executes exactly the demo's world actions, although the stand-in env senses 1 cm beyond every
    commanded pose: each plan's target is the demo's world window re-expressed on the sensed
    anchor and turned back on the same anchor, so the plan index, the window and the anchor
    index agree with training's and errors cannot accumulate."""
    from dexjax.data.containers import Demo

    monkeypatch.setattr(cover, "best_latents", lambda vae, chunks, *a: (chunks, chunks))
    monkeypatch.setattr(cover, "decode_chunks", lambda vae, z: z)
    pc = PolicyConfig(past_len=3, shift=2, chunk_len=6, execute=2)
    t = 9
    demos, envs = [], []
    for k in range(2):
        acts = np.zeros((t, 25))
        acts[:, 19] = acts[:, 23] = 1.0
        acts[:, 16] = np.arange(t) * 0.1 * (k + 1)
        demos.append(Demo(actions=acts, robot_state=acts,
                          object_pose=np.tile([0, 0, 0, 1, 0, 0, 0.0], (t, 1)), fps=30.0,
                          meta={"name": f"d{k}"}))
        envs.append(RecordingEnv(acts[0]))
    res = cover.replay_decoded(None, cover.CoverConfig(policy=pc), envs, demos)
    for env, d, r in zip(envs, demos, res):
        np.testing.assert_allclose(np.asarray(env.actions), d.actions, atol=1e-6)
        assert r[S.LIFTED] and r["within_3cm"]


def test_batched_python_rollout_equals_one_env_at_a_time():
    from dexjax.evaluate.rollout import rollout_python, rollout_python_batch

    pc = PolicyConfig(past_len=3, shift=2, chunk_len=6, execute=2)
    rng = np.random.default_rng(0)
    w = rng.normal(size=(3 * 25, 6 * 25)) * 0.01

    def plan(buffer, obj, pad):  # a fixed random linear "policy"
        return (np.asarray(buffer).reshape(-1) @ w).reshape(6, 25) + pad.sum()

    starts = rng.normal(size=(3, 25))
    one = [rollout_python(pc, plan, RecordingEnv(s), 7) for s in starts]
    batch = rollout_python_batch(
        pc, lambda b, o, p: np.stack([plan(b[i], o[i], p[i]) for i in range(len(b))]),
        [RecordingEnv(s) for s in starts], 7)
    for i in range(3):
        for key in ("actions", "states", "plans"):
            np.testing.assert_allclose(batch[key][i], one[i][key], atol=1e-9)


def test_best_z_with_the_anchor_offset_recovers_a_chunk_started_off_its_anchor():
    """A chunk decoded from a known z and then started 1-2 cm and a few degrees off its anchor
    (dexjax.spaces.offset_chunk, independently of the search): the search over z and the offset
    brings the wrist back within a fraction of a millimetre; the search over z alone cannot."""
    from dexjax.spaces import offset_chunk

    vae = tiny_vae()
    z_true = jax.random.normal(jax.random.PRNGKey(2), (16, CFG.latent_dim))
    offset = jax.random.normal(jax.random.PRNGKey(4), (16, 6))
    chunks = offset_chunk(decode_fn(vae.params, CFG)(z_true) * vae.std + vae.mean, offset)
    z, _ = cover.best_latents(vae, chunks, steps=800, lr=0.05, anchor_offset=True)
    assert z.shape == (16, CFG.latent_dim + 6)
    err = cover.chunk_errors(chunks, cover.decode_chunks(vae, z))
    z_only, _ = cover.best_latents(vae, chunks, steps=800, lr=0.05)
    err_z = cover.chunk_errors(chunks, cover.decode_chunks(vae, z_only))
    assert np.median(err["wrist_mm"]) < 0.5
    assert np.median(err_z["wrist_mm"]) > 5 * np.median(err["wrist_mm"])
    with pytest.raises(ValueError, match="expected"):
        cover.decode_chunks(vae, jnp.zeros((2, CFG.latent_dim + 1)))
