"""How well the frozen VAE decoder covers the task: its floor on the demos, and a decoded replay.

The latent policy can only ever execute chunks the decoder can express. ``vae_cover`` measures
that ceiling before any policy is trained (``dexjax vae cover``, and the quickstart after the VAE):

1. Best z. For every chunk of every validated demo (actions[k .. k+N-1], anchored as the policy's
   targets are: on robot_state[k], the state sensed before action k), the latent that the decoder
   turns into the chunk best: a batched Adam descent on z through the frozen decoder, from the
   encoder's mean, on the tolerance-weighted loss of training (dexjax.spaces.loss_weights).
   With PolicyConfig.uses_anchor_offset the search also finds the offset of the chunk's start from
   its anchor (dexjax.spaces.offset_chunk), as such a latent policy predicts it.
2. Floor: the best-z chunk's error in physical units, per chunk (joints mean |error| rad, wrist
   Euclidean mm, wrist rotation deg, each averaged over the chunk's frames), median and p95 over
   chunks. The encoder's own reconstruction (z = mean) is reported beside it.
3. Replay: each demo executed open loop in C MuJoCo through decoded chunks exactly as Algorithm 1
   executes a plan (dexjax.evaluate.rollout.rollout_python_batch): at every plan the target is
   the policy's training window at that frame (dexjax.train.policy_data.window_indices) of the demo's
   world actions, expressed in the frame of the SENSED state buffer[anchor_index] as at
   execution; its best-z chunk is decoded, turned back to world on that anchor, and H actions are
   executed. This is what a policy that always asks for the demo's motion could do with this
   decoder: a demo passes when the cube is lifted (lifted) and ends within 3 cm of the demo's
   recorded final position (within_3cm).

Shape letters: C chunks, N chunk length, A = 25, D latent, P plans per demo.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dexjax import schema as S
from dexjax.configs import check_positive_ints
from dexjax.data.coverage import coverage_report
from dexjax.data.windows import load_prior
from dexjax.evaluate.rollout import DEFAULT_BLEND, check_blend, rollout_python_batch
from dexjax.models.policy import PolicyConfig
from dexjax.models.vae import decode_fn, encode_fn
from dexjax.sim.cenv import CEnv
from dexjax.spaces import (
    HAND,
    OBJ_POS,
    OFFSET_DIM,
    Tolerances,
    chunk_in_frame,
    chunk_to_world,
    loss_weights,
    offset_chunk,
)
from dexjax.train.metrics import action_errors
from dexjax.train.policy_data import window_indices

WITHIN_M = 0.03
"""m, a decoded replay ends within this distance of the demo's recorded final cube position."""


@dataclasses.dataclass(frozen=True)
class CoverConfig:
    """Settings of ``vae_cover``.

    Attributes:
        policy: the chunking of Algorithm 1 used by the replay (L, n, H; its chunk_len and
            chunk_frame must be the VAE's).
        steps: Adam steps of the best-z search. 100 suffice: on the default quickstart's VAE
            and demos (1,605 chunks, lr 0.05, with the anchor offset) the floor's medians after
            100, 150, 300 and 600 steps were 0.0253 / 0.0253 / 0.0252 / 0.0250 rad, 2.87 / 2.86
            / 2.87 / 2.86 mm and 0.853 / 0.851 / 0.853 / 0.855 deg (p95 within 1% too), and the
            search is most of the cover's time (it runs again at every plan of the replay).
        lr: Adam learning rate on z (normalised latent units).
        tolerances: the weights of the search's loss (as in training; None = plain MSE).
        batch: chunks per optimiser batch (bounds memory).
        blend: how the replay's plans meet (dexjax.evaluate.rollout.BLENDS), as the policies
            are executed (EvalConfig.blend).
    """

    policy: PolicyConfig = PolicyConfig()
    steps: int = 100
    lr: float = 0.05
    tolerances: Tolerances | None = Tolerances()
    batch: int = 8192
    blend: str = DEFAULT_BLEND

    def __post_init__(self):
        check_positive_ints(self, "steps", "batch")
        if not self.lr > 0:
            raise ValueError(f"CoverConfig.lr is {self.lr!r}; expected > 0")
        check_blend(self.blend, "CoverConfig.blend")


def best_latents(vae, chunks: jax.Array, steps: int = 100, lr: float = 0.05,
                 tolerances: Tolerances | None = Tolerances(),
                 anchor_offset: bool = False) -> tuple[jax.Array, jax.Array]:
    """The latent whose decoding best matches each chunk, by batched Adam through the frozen
    decoder (every chunk's z is independent; the loss is their sum).

    Args:
        vae: a dexjax.train.vae_checkpoint.TrainedVAE.
        chunks: [C, N, A] physical units, in the VAE's chunk_frame.
        steps, lr: Adam on z, started at the encoder's mean.
        tolerances: per-group weights of the squared error (None = plain normalised MSE).
        anchor_offset: search the anchor offset too (dexjax.spaces.offset_chunk, started at
            zero), as a latent policy with PolicyConfig.anchor_offset predicts it.

    Returns:
        (z [C, D] best latents ([C, D + 6] with the offset after z), z0 the same at the start:
        the encoder's means).
    """
    x = (jnp.asarray(chunks, jnp.float32) - vae.mean) / vae.std
    return _search(vae.params, vae.cfg, vae.mean, vae.std, x, loss_weights(vae.std, tolerances),
                   steps, lr, anchor_offset)


def _decoder(params, cfg, mean, std, anchor_offset: bool):
    """z [C, D] (or [C, D + 6] with the anchor offset) -> normalised chunks [C, N, A]; mean,
    std [A]: the VAE's chunk statistics (the offset acts in physical units)."""
    dec = decode_fn(params, cfg)
    if not anchor_offset:
        return dec
    d = cfg.latent_dim
    return lambda p: (offset_chunk(dec(p[:, :d]) * std + mean, p[:, d:]) - mean) / std


@functools.partial(jax.jit, static_argnames=("cfg", "steps", "lr", "anchor_offset"))
def _search(params, cfg, mean, std, x, weights, steps: int, lr: float, anchor_offset: bool):
    """Adam on z from the encoder's mean: x [C, N, A] normalised -> (z, z0)."""
    z0 = encode_fn(params, cfg)(x)[0]
    if anchor_offset:
        z0 = jnp.concatenate([z0, jnp.zeros((z0.shape[0], OFFSET_DIM), z0.dtype)], axis=-1)
    dec = _decoder(params, cfg, mean, std, anchor_offset)
    loss = lambda z: jnp.sum(jnp.mean(weights * (dec(z) - x) ** 2, axis=(1, 2)))
    opt = optax.adam(lr)

    def step(carry, _):
        z, s = carry
        u, s = opt.update(jax.grad(loss)(z), s, z)
        return (optax.apply_updates(z, u), s), None

    (z, _), _ = jax.lax.scan(step, (z0, opt.init(z0)), None, length=steps)
    return z, z0


def decode_chunks(vae, z: jax.Array) -> jax.Array:
    """z [C, D] (or [C, D + 6]: z, then the anchor offset) -> decoded chunks [C, N, A] in
    physical units (in the VAE's chunk_frame)."""
    d = vae.cfg.latent_dim
    if z.shape[-1] not in (d, d + OFFSET_DIM):
        raise ValueError(f"z has shape {z.shape}; expected [C, {d}] or [C, {d + OFFSET_DIM}] "
                         "(with the anchor offset)")
    dec = _decoder(vae.params, vae.cfg, vae.mean, vae.std, z.shape[-1] != d)
    return dec(z) * vae.std + vae.mean


def chunk_errors(truth: jax.Array, decoded: jax.Array) -> dict[str, np.ndarray]:
    """Per-chunk errors [C] of decoded vs true chunks [C, N, A] (same frame): joint_rad (mean
    |error| over joints and frames), wrist_mm (Euclidean, frame mean), rot_deg (frame mean)."""
    e = action_errors(jnp.asarray(truth), jnp.asarray(decoded))
    return {"joint_rad": np.asarray(e["joint_rad"].mean(-1)),
            "wrist_mm": np.asarray(e["wrist_dist_mm"].mean(-1)),
            "rot_deg": np.asarray(e["rot_deg"].mean(-1))}


def _summary(errs: dict[str, np.ndarray]) -> dict:
    return {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
            for k, v in errs.items()}


def demo_chunks(demos: Sequence, n: int, chunk_frame: str) -> np.ndarray:
    """Every chunk (stride 1) of every demo, anchored like the policy's targets with
    state_source "sensed": actions[k .. k+n-1] relative to robot_state[k] -> [C, n, A] physical
    units. (With "estimate" the anchor is the estimated state, which on clean demos is within a
    fraction of a millimetre of the recorded one: the hand tracks its commands.)"""
    out = []
    for d in demos:
        a, s = jnp.asarray(d.actions, jnp.float32), jnp.asarray(d.robot_state, jnp.float32)
        k = jnp.arange(d.num_frames - n + 1)
        idx = k[:, None] + jnp.arange(n)[None]
        out.append(np.asarray(chunk_in_frame(a[idx], s[k], chunk_frame)))
    return np.concatenate(out)


def world_windows(cfg: PolicyConfig, demo, t: int) -> np.ndarray:
    """The policy's target window at frame t of a demo, in world coordinates: actions[t-L+n ..
    t-L+n+N-1] clipped into the demo (its first / last action repeated, as in training) ->
    [N, A]."""
    last = demo.num_frames - 1
    _, _, ti, _ = window_indices(cfg, min(t, last), 0, last)
    return np.asarray(demo.actions, np.float32)[np.asarray(ti)]


def replay_decoded(vae, cfg: CoverConfig, envs: Sequence, demos: Sequence) -> list[dict]:
    """Each demo executed open loop through decoded chunks as Algorithm 1 executes a plan, all
    demos in lockstep (dexjax.evaluate.rollout.rollout_python_batch): at the plan of frame t the
    target is the demo's world window (``world_windows``) in the frame of the SENSED anchor
    buffer[anchor_index], its best z is searched (``best_latents``), decoded and turned back to
    world on the same anchor. The cube starts at each demo's recorded start.

    Args:
        vae: a TrainedVAE. cfg: settings (cfg.policy gives L, n, N, H).
        envs: one CEnv per demo. demos: the demos (one length: DTW-aligned).

    Returns:
        one dict per demo: lifted, nan, within_3cm, final_error_m (to the demo's recorded final
        cube position), final_pos.
    """
    pc = cfg.policy
    steps = max(d.num_frames for d in demos)
    for env, d in zip(envs, demos):
        env.reset(0, cube_pos=np.asarray(d.object_pose[0, OBJ_POS]),
                  start=np.asarray(d.actions[0]))
    plan_index = iter(range(10**9))

    def plan(buffers, _object_poses, _pads):
        t = next(plan_index) * pc.execute
        anchors = jnp.asarray(buffers[:, pc.anchor_index], jnp.float32)
        world = jnp.asarray(np.stack([world_windows(pc, d, t) for d in demos]))
        z, _ = best_latents(vae, chunk_in_frame(world, anchors, pc.chunk_frame), cfg.steps,
                            cfg.lr, cfg.tolerances, pc.uses_anchor_offset)
        return np.asarray(chunk_to_world(decode_chunks(vae, z), anchors, pc.chunk_frame))

    rollout_python_batch(pc, plan, list(envs), steps, blend=cfg.blend)
    out = []
    for env, d in zip(envs, demos):
        final = np.asarray(env.measure()[1][:3])
        err = float(np.linalg.norm(final - np.asarray(d.object_pose[-1, :3])))
        out.append({**env.metrics(), "final_pos": final.tolist(), "final_error_m": err,
                    "within_3cm": bool(err < WITHIN_M), "name": d.meta.get("name", "?")})
    return out


def vae_cover(vae, demos: Sequence, env_cfg, cfg: CoverConfig = CoverConfig(),
              coverage: dict | None = None) -> dict:
    """Floor and decoded replay of a VAE on validated demos (module docstring).

    Args:
        vae: a dexjax.train.vae_checkpoint.TrainedVAE.
        demos: the validated demos (list of dexjax.data.containers.Demo, 30 fps).
        env_cfg: the task (dexjax.sim.task.EnvConfig, e.g. dexjax.sim.demos.task_config).
        cfg: settings; cfg.policy's chunk_len and chunk_frame must be the VAE's.
        coverage: a prior coverage report (dexjax.data.coverage.coverage_report) to include.

    Returns:
        {"floor": {joint_rad, wrist_mm, rot_deg: {median, p95}}, "encoder": the same for z =
        encoder mean, "replay": {demos, lifted_rate, within_3cm_rate, per_demo}, "coverage":
        {demo_nn_rad_median, prior_nn_rad_median, ...}, "settings": {...}}.
    """
    pc = cfg.policy
    if (pc.chunk_len, pc.chunk_frame) != (vae.cfg.chunk_len, vae.cfg.chunk_frame):
        raise ValueError(f"CoverConfig.policy has chunk_len {pc.chunk_len}, chunk_frame "
                         f"{pc.chunk_frame!r}; the VAE has {vae.cfg.chunk_len}, "
                         f"{vae.cfg.chunk_frame!r}; expected the same")
    if not demos:
        raise ValueError("vae_cover: no demos given (none passed validation?)")

    def search(chunks):
        zs = [best_latents(vae, chunks[i:i + cfg.batch], cfg.steps, cfg.lr, cfg.tolerances,
                           pc.uses_anchor_offset)
              for i in range(0, len(chunks), cfg.batch)]
        return jnp.concatenate([z for z, _ in zs]), jnp.concatenate([z0 for _, z0 in zs])

    chunks = demo_chunks(demos, pc.chunk_len, pc.chunk_frame)
    z, z0 = search(chunks)
    floor = _summary(chunk_errors(chunks, decode_chunks(vae, z)))
    encoder = _summary(chunk_errors(chunks, decode_chunks(vae, z0)))

    envs = [CEnv(dataclasses.replace(env_cfg, noise_scale=0.0)) for _ in demos]
    per_demo = [{k: r[k] for k in ("name", S.LIFTED, "within_3cm", "final_error_m")}
                for r in replay_decoded(vae, cfg, envs, demos)]
    cov = {k: (coverage or {}).get(k) for k in ("demo_nn_rad_median", "prior_nn_rad_median")}
    cov.update({k: v for k, v in (coverage or {}).items() if k not in cov})
    return {
        "floor": floor,
        "encoder": encoder,
        "replay": {"demos": len(demos),
                   S.LIFTED_RATE: float(np.mean([r[S.LIFTED] for r in per_demo])),
                   "within_3cm_rate": float(np.mean([r["within_3cm"] for r in per_demo])),
                   "per_demo": per_demo},
        "coverage": cov,
        "settings": {"chunks": int(len(chunks)), "steps": cfg.steps, "lr": cfg.lr,
                     "chunk_frame": pc.chunk_frame, "past_len": pc.past_len, "shift": pc.shift,
                     "execute": pc.execute, "anchor_offset": pc.uses_anchor_offset,
                     "blend": cfg.blend},
    }


def cover_report(prior, vae, demos: Sequence, env_cfg, cfg: CoverConfig = CoverConfig()) -> dict:
    """``vae_cover`` with the prior's coverage of the demos' hand poses: what ``dexjax vae cover``
    and the quickstart write. prior: the PriorDataset the VAE was trained on (or its folder)."""
    prior = load_prior(prior) if not hasattr(prior, "frames") else prior
    joints = np.concatenate([np.asarray(d.actions)[:, HAND] for d in demos])
    return vae_cover(vae, demos, env_cfg, cfg, coverage=coverage_report(prior, joints))


def format_cover(report: dict) -> str:
    """A short table of a ``vae_cover`` report."""
    def errors(e: dict) -> str:
        return "   ".join(f"{name} {e[k]['median']:.{p}f} / {e[k]['p95']:.{p}f} {unit}"
                           for name, k, unit, p in (("joints", "joint_rad", "rad", 3),
                                                    ("wrist", "wrist_mm", "mm", 1),
                                                    ("rotation", "rot_deg", "deg", 2)))

    r, c = report["replay"], report["coverage"]
    lines = ["decoder floor on the demos (median / p95 over chunks):",
             f"  best z      {errors(report['floor'])}",
             f"  encoder z   {errors(report['encoder'])}",
             f"decoded replay of {r['demos']} demos: lifted {r[S.LIFTED_RATE]:.0%}, within 3 cm "
             f"of the recorded end {r['within_3cm_rate']:.0%}"]
    if c.get("demo_nn_rad_median") is not None:
        demo, prior = c["demo_nn_rad_median"], c["prior_nn_rad_median"]
        lines.append(f"coverage: nearest prior frame (16 joints) median {demo:.3f} rad for demo "
                     f"frames vs {prior:.3f} rad for held-out prior frames ({demo / prior:.2f}x)")
    return "\n".join(lines)
