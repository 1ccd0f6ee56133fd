"""The ACT-style behaviour-cloning transformer (Liconti et al. 2024, step 2; FACTS.md 1 and 4).

Shape letters: B batch, L past robot states (``past_len``), N chunk length, D latent size of the
VAE, A = 25 action dims, E = d_model.

    states [B, L, A] --Dense--> L tokens \
    object [B, O] --Dense--> 1 token      +-- + learned position embeddings -> encoder (pre-LN)
    (optional ACT style latent)  -> 1 token /                                        |
    learned queries [Q, E] -> decoder (self-attention, cross-attention to the encoder) -> head

Two heads (``PolicyConfig.head``):
    "latent": one query -> z [B, D]; the frozen VAE decoder turns z into tau [B, N, A] (the paper);
        with ``anchor_offset`` also where the chunk starts from its anchor (6 numbers).
    "direct": N queries -> tau [B, N, A] directly (the baseline of the paper).

Everything is in normalised units (per-dimension mean/std of the VAE's prior data for states and
actions, the demos' own statistics for the object pose). Padded state tokens (the start of an
episode, where fewer than L states exist) are excluded from attention through ``state_pad``.

Index convention (shared with dexjax.train.policy_data and dexjax.evaluate.rollout): the L input
states are those sensed at frames t-L+1 .. t (t = the latest; the state of frame t is sensed
before the action of frame t is commanded, so it follows action t-1), and the chunk is the actions
of frames t-L+n .. t-L+n+N-1: ``tau[j]`` is the action of frame t-L+n+j, the window of actions
t-L .. t-1 that led to the L states, shifted by n. Algorithm 1 of the paper executes tau[L-n+k],
k = 1..H, counted from 1 as in the paper: 0-based ``tau[L-n+k-1]``, the actions of frames
t .. t+H-1. ``execute_slice`` gives that slice. (The paper's H < n + N - L is one stricter than
these indices need; it is kept as the paper states it.)

This module is pure Flax (init/apply); training lives in dexjax.train (policy_loop; its windows:
policy_data; its loss: policy_loss).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from dexjax.configs import check_positive_ints
from dexjax.spaces import (
    ACTION_DIM,
    OBJECT_INPUTS,
    OFFSET_DIM,
    STATE_SOURCES,
    check_chunk_frame,
    check_object_input,
)

HEADS = ("latent", "direct")


ACT_SIZES = {"d_model": 512, "ff": 3200, "heads": 8, "enc_layers": 4, "dec_layers": 1,
             "dropout": 0.1}
"""ACT's network sizes (FACTS.md 4; ``PolicyConfig.paper``)."""


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """The policy network and the chunking of Algorithm 1.

    Attributes:
        head: "latent" (predict z, decoded by the frozen VAE decoder) or "direct" (predict the
            N x 25 actions: the baseline).
        past_len: L, number of past robot states given to the policy.
        shift: n, frames between the first input state and the first frame of the chunk.
        chunk_len: N, frames per chunk (must equal the VAE's chunk_len for the latent head).
        execute: H, actions executed per plan; the paper's constraint H < n + N - L holds.
        latent_dim: D, the VAE's latent size (the latent head's output size).
        d_model: E, token width.
        heads: attention heads (must divide d_model).
        enc_layers: transformer encoder layers.
        dec_layers: transformer decoder layers (ACT uses 7 but only the first one's output;
            LeRobot uses 1).
        ff: width of the feed-forward blocks.
        dropout: dropout rate in training.
        style_latent: ACT's CVAE style latent (an encoder over the target chunk in training,
            zero at inference); off by default.
        style_dim: size of the style latent.
        style_kl_weight: KL weight of the style latent (ACT: 10).
        action_dim: A.
        object_input: what the policy sees of the object (dexjax.spaces.OBJECT_INPUTS, through
            dexjax.spaces.object_features): "pose_reach" = the object pose and its position in
            the hand's frame (10 numbers, dexjax's default), "pose" = the object pose alone (7,
            the paper's). Its size is ``object_dim`` (a property: a saved config's
            ``object_dim`` key is accepted when it agrees, dexjax.configs.from_dict).
        chunk_frame: how the chunk holds the wrist (dexjax.spaces.CHUNK_FRAMES), the VAE's:
            "anchor" = relative to the sensed state from which the chunk starts (``anchor_index``
            of the state buffer), "absolute" = world (the paper).
        state_source: what the buffer holds when a plan is made (dexjax.spaces.STATE_SOURCES):
            "sensed" states (the paper) or the "estimate" from the sensed states and the
            commanded actions (dexjax.spaces.estimate_states: much less noisy); the anchor and
            the inputs come from it, in training and at execution alike.
        anchor_offset: the latent head also predicts where its decoded chunk starts relative
            to the anchor (dexjax.spaces.offset_chunk: 6 numbers, a wrist move and turn), so a
            plan can lead the hand back from a drifted or lagging sensed pose: every prior chunk,
            hence every decoded one, starts at its own anchor. Used by the latent head in the
            "anchor" chunk frame only (``uses_anchor_offset``): the direct head predicts its
            whole chunk and can start it anywhere already, and the paper's "absolute" setting
            has no anchor. Off here (the paper's latent head); the quickstart presets
            (dexjax.presets.quickstart_config) turn it on. Measured on the default quickstart
            (same prior, VAE, demos, seed): the decoded replay of the 20 demos lifted 95% /
            ended within 3 cm 85% without it, 100% / 100% with it (decoder floor 3.9 -> 2.9
            mm, 1.47 -> 0.85 deg).
    """

    head: str = "latent"
    past_len: int = 10
    shift: int = 5
    chunk_len: int = 15
    execute: int = 5
    latent_dim: int = 20
    d_model: int = 128
    heads: int = 4
    enc_layers: int = 2
    dec_layers: int = 1
    ff: int = 512
    dropout: float = 0.1
    style_latent: bool = False
    style_dim: int = 32
    style_kl_weight: float = 10.0
    action_dim: int = ACTION_DIM
    object_input: str = "pose_reach"
    chunk_frame: str = "anchor"
    state_source: str = "estimate"
    anchor_offset: bool = False

    def __post_init__(self):
        check_chunk_frame(self.chunk_frame, "PolicyConfig.chunk_frame")
        check_object_input(self.object_input, "PolicyConfig.object_input")
        if self.state_source not in STATE_SOURCES:
            raise ValueError(f"PolicyConfig.state_source is {self.state_source!r}; expected one "
                             f"of {STATE_SOURCES}")
        if self.head not in HEADS:
            raise ValueError(f"PolicyConfig.head is {self.head!r}; expected one of {HEADS}")
        check_positive_ints(
            self, "past_len", "chunk_len", "execute", "latent_dim", "d_model", "heads",
            "enc_layers", "dec_layers", "ff", "style_dim", "action_dim",
        )
        if not isinstance(self.shift, int) or isinstance(self.shift, bool) or self.shift < 0:
            raise ValueError(f"PolicyConfig.shift (n) must be an int >= 0, got {self.shift!r}")
        if self.shift > self.past_len:
            raise ValueError(
                f"PolicyConfig.shift n={self.shift} > past_len L={self.past_len}: the chunk would "
                f"start after the next frame to execute (index L - n = {self.past_len - self.shift}"
                " < 0); expected n <= L"
            )
        bound = self.shift + self.chunk_len - self.past_len
        if not self.execute < bound:
            raise ValueError(
                f"PolicyConfig.execute H={self.execute} violates H < n + N - L = {self.shift} + "
                f"{self.chunk_len} - {self.past_len} = {bound} (Algorithm 1: the H executed actions "
                "tau[L-n+k], k = 1..H, must lie inside the chunk of N)"
            )
        if self.chunk_frame == "anchor" and self.shift < 1:
            raise ValueError(
                "PolicyConfig.shift n=0 with chunk_frame 'anchor': the anchor is the sensed state "
                "before the chunk's first action (buffer index n - 1); expected n >= 1"
            )
        if self.d_model % self.heads:
            raise ValueError(
                f"PolicyConfig.d_model={self.d_model} is not divisible by heads={self.heads}"
            )
        if not (0.0 <= self.dropout < 1.0):
            raise ValueError(f"PolicyConfig.dropout must be in [0, 1), got {self.dropout!r}")
        if not (self.style_kl_weight >= 0.0):
            raise ValueError(
                f"PolicyConfig.style_kl_weight must be >= 0, got {self.style_kl_weight}"
            )

    @classmethod
    def paper(cls, **changes) -> PolicyConfig:
        """ACT's sizes (FACTS.md 4: E 512, ff 3200, 8 heads, 4 encoder layers, 1 decoder layer
        (LeRobot's), dropout 0.1); ``changes`` override any field, the others keep their
        defaults."""
        return cls(**{**ACT_SIZES, **changes})

    @property
    def object_dim(self) -> int:
        """O, the size of the object input (``object_input``'s)."""
        return OBJECT_INPUTS[self.object_input]

    @property
    def execute_start(self) -> int:
        """0-based index into tau of the first executed action (the paper's tau[L-n+1])."""
        return self.past_len - self.shift

    @property
    def anchor_index(self) -> int:
        """Index into the L-state buffer of the chunk's anchor: the state sensed at frame
        t-L+n, just before the chunk's first action (frame t-L+n) is commanded; n - 1."""
        return self.shift - 1

    @property
    def num_queries(self) -> int:
        return 1 if self.head == "latent" else self.chunk_len

    @property
    def uses_anchor_offset(self) -> bool:
        """Whether the chunk is decode(z) started from a predicted anchor offset (anchor_offset,
        latent head, "anchor" chunk frame)."""
        return self.anchor_offset and self.head == "latent" and self.chunk_frame == "anchor"

    @property
    def latent_output_dim(self) -> int:
        """Width of the latent head's prediction: z [D], then the anchor offset [6] if used."""
        return self.latent_dim + (OFFSET_DIM if self.uses_anchor_offset else 0)


def execute_slice(cfg: PolicyConfig) -> slice:
    """The H executed entries of a chunk: 0-based tau[L-n : L-n+H] = the paper's tau[L-n+k],
    k = 1..H (1-based)."""
    return slice(cfg.execute_start, cfg.execute_start + cfg.execute)



class _FeedForward(nn.Module):
    width: int
    out: int
    dropout: float

    @nn.compact
    def __call__(self, x, train: bool):
        x = nn.gelu(nn.Dense(self.width)(x))
        x = nn.Dropout(self.dropout, deterministic=not train)(x)
        return nn.Dense(self.out)(x)


class EncoderLayer(nn.Module):
    """Pre-LN self-attention block. x: [B, T, E]; mask: [B, 1, T, T] bool (True = attend)."""

    cfg: PolicyConfig

    @nn.compact
    def __call__(self, x, mask, train: bool):
        c = self.cfg
        drop = nn.Dropout(c.dropout, deterministic=not train)
        y = nn.LayerNorm()(x)
        y = nn.MultiHeadDotProductAttention(
            c.heads, dropout_rate=c.dropout, deterministic=not train
        )(y, y, mask=mask)
        x = x + drop(y)
        y = _FeedForward(c.ff, c.d_model, c.dropout)(nn.LayerNorm()(x), train)
        return x + drop(y)


class DecoderLayer(nn.Module):
    """Pre-LN decoder block: self-attention over the queries, cross-attention to the memory.

    q: [B, Q, E]; memory: [B, T, E]; mask: [B, 1, Q, T] bool (True = attend)."""

    cfg: PolicyConfig

    @nn.compact
    def __call__(self, q, memory, mask, train: bool):
        c = self.cfg
        drop = nn.Dropout(c.dropout, deterministic=not train)
        y = nn.LayerNorm()(q)
        y = nn.MultiHeadDotProductAttention(
            c.heads, dropout_rate=c.dropout, deterministic=not train
        )(y, y)
        q = q + drop(y)
        y = nn.MultiHeadDotProductAttention(
            c.heads, dropout_rate=c.dropout, deterministic=not train
        )(nn.LayerNorm()(q), memory, mask=mask)
        q = q + drop(y)
        y = _FeedForward(c.ff, c.d_model, c.dropout)(nn.LayerNorm()(q), train)
        return q + drop(y)


class StyleEncoder(nn.Module):
    """ACT's CVAE encoder: [CLS, target chunk tokens] -> (mean, logvar) [B, style_dim]."""

    cfg: PolicyConfig

    @nn.compact
    def __call__(self, tau, train: bool):
        c = self.cfg
        b = tau.shape[0]
        cls = self.param("cls", nn.initializers.normal(0.02), (1, 1, c.d_model))
        tokens = jnp.concatenate(
            [jnp.broadcast_to(cls, (b, 1, c.d_model)), nn.Dense(c.d_model)(tau)], axis=1
        )
        pos = self.param("pos", nn.initializers.normal(0.02), (1 + c.chunk_len, c.d_model))
        x = tokens + pos
        mask = jnp.ones((b, 1, x.shape[1], x.shape[1]), bool)
        for _ in range(c.enc_layers):
            x = EncoderLayer(c)(x, mask, train)
        stats = nn.Dense(2 * c.style_dim)(nn.LayerNorm()(x[:, 0]))
        return jnp.split(stats, 2, axis=-1)


class ACTPolicy(nn.Module):
    """The policy network; see the module docstring. Modules take a batch [B, ...]."""

    cfg: PolicyConfig

    @nn.compact
    def __call__(
        self,
        states: jax.Array,
        object_pose: jax.Array,
        state_pad: jax.Array,
        target: jax.Array | None = None,
        train: bool = False,
    ) -> tuple[jax.Array, jax.Array]:
        """One forward pass.

        Args:
            states: [B, L, A] normalised past robot states, oldest first.
            object_pose: [B, object_dim] normalised object input
                (dexjax.spaces.object_features of ``object_input``).
            state_pad: [B, L] bool, True where the state is padding (not attended to).
            target: [B, N, A] normalised target chunk; used only by the style latent in training.
            train: dropout on, and the style latent sampled from its posterior (needs the
                'dropout' and 'style' rngs).

        Returns:
            (pred, kl): pred is z [B, D] (latent head; [B, D + 6] with the anchor offset after
            z) or tau [B, N, A] (direct head); kl [B] is
            the style latent's KL to N(0, I) in nats (zeros when the style latent is off or not
            in training).
        """
        c = self.cfg
        b, n_states = states.shape[0], states.shape[1]
        if states.shape[1:] != (c.past_len, c.action_dim):
            raise ValueError(
                f"states: expected [B, {c.past_len}, {c.action_dim}], got {states.shape}"
            )
        if object_pose.shape != (b, c.object_dim):
            raise ValueError(
                f"object_pose: expected [{b}, {c.object_dim}], got {object_pose.shape}"
            )
        if state_pad.shape != (b, n_states):
            raise ValueError(f"state_pad: expected [{b}, {n_states}], got {state_pad.shape}")

        tokens = [
            nn.Dense(c.d_model, name="state_embed")(states),
            nn.Dense(c.d_model, name="object_embed")(object_pose)[:, None],
        ]
        keep = [~state_pad, jnp.ones((b, 1), bool)]
        kl = jnp.zeros((b,), states.dtype)
        if c.style_latent:
            if train and target is not None:
                mean, logvar = StyleEncoder(c, name="style_encoder")(target, train)
                eps = jax.random.normal(self.make_rng("style"), mean.shape, mean.dtype)
                style = mean + jnp.exp(0.5 * logvar) * eps
                kl = 0.5 * jnp.sum(jnp.exp(logvar) + mean**2 - 1.0 - logvar, axis=-1)
            else:
                style = jnp.zeros((b, c.style_dim), states.dtype)
            tokens.append(nn.Dense(c.d_model, name="style_embed")(style)[:, None])
            keep.append(jnp.ones((b, 1), bool))
        x = jnp.concatenate(tokens, axis=1)
        keep = jnp.concatenate(keep, axis=1)
        pos = self.param("pos_embed", nn.initializers.normal(0.02), x.shape[1:])
        x = x + pos
        enc_mask = jnp.broadcast_to(keep[:, None, None, :], (b, 1, x.shape[1], x.shape[1]))
        for i in range(c.enc_layers):
            x = EncoderLayer(c, name=f"encoder_{i}")(x, enc_mask, train)
        memory = nn.LayerNorm(name="encoder_norm")(x)

        queries = self.param("queries", nn.initializers.normal(0.02), (c.num_queries, c.d_model))
        q = jnp.broadcast_to(queries, (b, c.num_queries, c.d_model))
        dec_mask = jnp.broadcast_to(keep[:, None, None, :], (b, 1, c.num_queries, x.shape[1]))
        for i in range(c.dec_layers):
            q = DecoderLayer(c, name=f"decoder_{i}")(q, memory, dec_mask, train)
        q = nn.LayerNorm(name="decoder_norm")(q)
        if c.head == "latent":
            return nn.Dense(c.latent_output_dim, name="latent_head")(q[:, 0]), kl
        return nn.Dense(c.action_dim, name="action_head")(q), kl


def init_policy(cfg: PolicyConfig, key: jax.Array) -> dict:
    """Initial parameters of ``ACTPolicy(cfg)`` (a plain pytree)."""
    states = jnp.zeros((1, cfg.past_len, cfg.action_dim), jnp.float32)
    obj = jnp.zeros((1, cfg.object_dim), jnp.float32)
    pad = jnp.zeros((1, cfg.past_len), bool)
    target = jnp.zeros((1, cfg.chunk_len, cfg.action_dim), jnp.float32)
    k_params, k_drop, k_style = jax.random.split(key, 3)
    variables = ACTPolicy(cfg).init(
        {"params": k_params, "dropout": k_drop, "style": k_style},
        states,
        obj,
        pad,
        target,
        train=cfg.style_latent,
    )
    return variables["params"]


def predict_chunk(
    cfg: PolicyConfig,
    params: dict,
    decode: Callable[[jax.Array], jax.Array] | None,
    states: jax.Array,
    object_pose: jax.Array,
    state_pad: jax.Array,
) -> jax.Array:
    """The chunk the policy plans (inference, no dropout), normalised units.

    Args:
        decode: the frozen VAE decoder z [B, D] -> tau [B, N, A] (needed for the latent head;
            ignored for the direct head).
        states: [B, L, A]; object_pose: [B, object_dim] features; state_pad: [B, L] bool.

    Returns:
        tau: [B, N, A] normalised.
    """
    pred, _ = ACTPolicy(cfg).apply({"params": params}, states, object_pose, state_pad)
    return chunk_from_prediction(cfg, pred, decode)


def chunk_from_prediction(
    cfg: PolicyConfig, pred: jax.Array, decode: Callable[[jax.Array], jax.Array] | None
) -> jax.Array:
    """The network's output -> the chunk tau [B, N, A]: decoded z (latent head) or as is."""
    if cfg.head == "direct":
        return pred
    if decode is None:
        raise ValueError("the latent head needs the VAE decoder (decode=None given)")
    tau = decode(pred)
    if tau.shape[1:] != (cfg.chunk_len, cfg.action_dim):
        raise ValueError(
            f"the VAE decoder gives chunks of shape {tau.shape[1:]}; the policy expects"
            f" ({cfg.chunk_len}, {cfg.action_dim}) (chunk_len must match the VAE's)"
        )
    return tau
