"""The LSTM VAE over chunks of actions (Liconti et al. 2024, step 1 of the method).

Shape letters: B batch, N chunk length (frames), A = 25 action dims, H LSTM hidden size, D latent.
All chunks are in normalised units (per-dimension mean/std of the prior's chunks) and in the
representation ``chunk_frame`` (dexjax.spaces.CHUNK_FRAMES): by default the wrist relative to
the pose the hand is at when the chunk starts (the hand's own frame), or absolute (the paper).

    tau [B, N, A] -> LSTM encoder -> h [B, H] (tanh) -> MLP -> mean, logvar [B, D]
    z [B, D] -> MLP -> h_hat [B, H] (tanh) -> LSTM decoder seeded by h_hat, fed h_hat at each of
    the N steps -> tanh -> linear -> tau_hat [B, N, A]

Loss (the paper's, with means instead of sums so gamma does not depend on N, H or A):
    mean_{n,a} c_a (tau - tau_hat)^2 + mean_h (h - h_hat)^2 + gamma * w(step) * sum_d KL_d,
each averaged over the batch; w ramps linearly from 0 to 1 over ``kl_warmup`` steps (1 if 0);
c [A] are per-dimension weights (dexjax.spaces.loss_weights: errors measured against the task's
tolerances; all ones gives the paper's plain MSE).

The policy uses the frozen decoder: ``decode_fn(params, cfg)(z) -> tau_hat``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.linen.recurrent import DenseParams

from dexjax import schema as S
from dexjax.configs import check_positive_ints
from dexjax.spaces import ACTION_DIM, check_chunk_frame


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """The chunk VAE.

    Attributes:
        latent_dim: D, size of z.
        chunk_len: N, frames per chunk (30 fps: 15 frames = 0.5 s).
        hidden: H, LSTM hidden size of the encoder and the decoder (64 trains 2000 steps of
            batch 256 in ~1-2 min on a 2-core CPU; 256 is a larger GPU-sized model).
        mlp: hidden layer sizes of the two MLPs (h -> mean/logvar and z -> h_hat); () = linear.
        gamma: KL weight. A trade-off measured on the default quickstart (same size, steps,
            seed): 1e-4 lets the decoder express the demos better (decoded replay, dexjax.
            evaluate.cover: lifted 100%, within 3 cm 90%, against 75% and 45% at 1e-3) but its
            latent space is too irregular for the policy to regress (latent policy loss 0.145 vs
            0.020; the cube lifted in 6% of clean episodes against 78%). 1e-3 is kept.
        kl_warmup: training steps over which the KL weight ramps linearly from 0 to ``gamma``
            (0: the full weight from the first step).
        action_dim: A, size of one frame (25 for the Faive-like hand).
        chunk_frame: how chunks hold the wrist (dexjax.spaces.CHUNK_FRAMES): "anchor" (relative
            to the pose before the chunk's first frame) or "absolute" (world; the paper).
    """

    latent_dim: int = 20
    chunk_len: int = 15
    hidden: int = 64
    mlp: tuple[int, ...] = (64,)
    gamma: float = 1e-3
    kl_warmup: int = 0
    action_dim: int = ACTION_DIM
    chunk_frame: str = "anchor"

    def __post_init__(self):
        check_chunk_frame(self.chunk_frame, "VAEConfig.chunk_frame")
        check_positive_ints(self, "latent_dim", "chunk_len", "hidden", "action_dim")
        if not isinstance(self.mlp, tuple) or any(
            not isinstance(m, int) or isinstance(m, bool) or m < 1 for m in self.mlp
        ):
            raise ValueError(f"VAEConfig.mlp must be a tuple of positive ints, got {self.mlp!r}")
        if not (self.gamma >= 0.0) or self.gamma == float("inf"):
            raise ValueError(f"VAEConfig.gamma must be finite and >= 0, got {self.gamma!r}")
        if not isinstance(self.kl_warmup, int) or self.kl_warmup < 0:
            raise ValueError(f"VAEConfig.kl_warmup must be an int >= 0, got {self.kl_warmup!r}")


class MLP(nn.Module):
    """Dense layers with ReLU between them; the last layer is linear."""

    sizes: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.sizes):
            x = nn.Dense(size, name=f"dense_{i}")(x)
            if i < len(self.sizes) - 1:
                x = nn.relu(x)
        return x


GATES = ("i", "f", "g", "o")
"""The LSTM's gates in the order their kernels are concatenated (flax's OptimizedLSTMCell)."""


class _LSTMParams(nn.Module):
    """The parameters of flax's ``OptimizedLSTMCell`` (same names, shapes and initialisers, so the
    same init key gives the same values and checkpoints load either way), concatenated over the
    gates: ``(n_in) -> (w_in [n_in, 4 H], w_rec [H, 4 H], bias [4 H])``."""

    hidden: int

    @nn.compact
    def __call__(self, n_in: int) -> tuple[jax.Array, jax.Array, jax.Array]:
        x = jnp.zeros((1, n_in), jnp.float32)
        h = jnp.zeros((1, self.hidden), jnp.float32)
        w_in, w_rec, bias = [], [], []
        init = nn.initializers
        for gate in GATES:
            k, _ = DenseParams(
                self.hidden, use_bias=False, kernel_init=init.lecun_normal(), name=f"i{gate}"
            )(x)
            kh, b = DenseParams(
                self.hidden, kernel_init=init.orthogonal(), bias_init=init.zeros_init(),
                name=f"h{gate}",
            )(h)
            w_in.append(k)
            w_rec.append(kh)
            bias.append(b)
        return (jnp.concatenate(w_in, -1), jnp.concatenate(w_rec, -1), jnp.concatenate(bias, -1))


def lstm_scan(
    x_proj: jax.Array, w_rec: jax.Array, carry: tuple[jax.Array, jax.Array], steps: int
) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
    """The LSTM recurrence over ``steps`` steps, its input projection already done.

    Args:
        x_proj: [B, steps, 4 H] the inputs times the input kernel plus the bias (gates i, f, g, o),
            or [B, 4 H] when every step gets the same input.
        w_rec: [H, 4 H] the recurrent kernel. carry: (c [B, H], h [B, H]).
    Returns: ((c, h) after the last step, h of every step [B, steps, H]).

    Every step is one matmul [B, H] x [H, 4 H] and elementwise gates. On a GPU the steps are
    unrolled (a rolled loop costs a device-to-host sync per step; with the hoisted projection,
    training at batch 4,096 ran 1.88x faster on an H200); elsewhere the loop stays rolled, as
    unrolling there only lengthens XLA's compile (13 s against 8 s for the default VAE's
    training on 2 CPU cores) and does not change the speed measurably.
    """

    def step(carry, x_t):
        c, h = carry
        gates = h @ w_rec + (x_proj if x_t is None else x_t)
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), h

    xs = None if x_proj.ndim == 2 else jnp.swapaxes(x_proj, 0, 1)
    unroll = steps if jax.default_backend() == "gpu" else 1
    carry, hs = jax.lax.scan(step, carry, xs, length=steps, unroll=unroll)
    return carry, jnp.swapaxes(hs, 0, 1)


class LSTM(nn.Module):
    """One LSTM layer, numerically flax's ``nn.RNN(nn.OptimizedLSTMCell(hidden))`` (its parameter
    tree under ``cell``) with the input projection of all steps done in one matmul before the
    recurrence (as cuDNN does) rather than once per step, and once for all steps when every step
    gets the same input (the VAE decoder)."""

    hidden: int

    def __call__(
        self,
        inputs: jax.Array,
        steps: int,
        initial_carry: tuple[jax.Array, jax.Array] | None = None,
    ) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        """inputs: [B, steps, I], or [B, I] fed at every step; initial_carry: (c, h) [B, H]
        (default zeros) -> ((c, h) [B, H] after the last step, outputs h [B, steps, H])."""
        w_in, w_rec, bias = self.cell(inputs.shape[-1])
        if initial_carry is None:
            zeros = jnp.zeros((inputs.shape[0], self.hidden), inputs.dtype)
            initial_carry = (zeros, zeros)
        return lstm_scan(inputs @ w_in + bias, w_rec, initial_carry, steps)

    def setup(self):
        self.cell = _LSTMParams(self.hidden)


class ChunkVAE(nn.Module):
    """LSTM VAE of action chunks; see the module docstring. Modules take a batch [B, ...]."""

    cfg: VAEConfig

    def setup(self):
        c = self.cfg
        self.encoder_lstm = LSTM(c.hidden)
        self.posterior = MLP((*c.mlp, 2 * c.latent_dim))
        self.to_hidden = MLP((*c.mlp, c.hidden))
        self.decoder_lstm = LSTM(c.hidden)
        self.readout = nn.Dense(c.action_dim)

    def encode(self, tau: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """tau: [B, N, A] normalised -> (mean [B, D], logvar [B, D], h [B, H] in (-1, 1))."""
        (_, h_last), _ = self.encoder_lstm(tau, tau.shape[1])
        h = jnp.tanh(h_last)
        stats = self.posterior(h)
        mean, logvar = jnp.split(stats, 2, axis=-1)
        return mean, logvar, h

    def decode_hidden(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """z: [B, D] -> (h_hat [B, H], tau_hat [B, N, A] normalised)."""
        h_hat = jnp.tanh(self.to_hidden(z))
        carry = (jnp.zeros_like(h_hat), h_hat)  # (c, h)
        _, out = self.decoder_lstm(h_hat, self.cfg.chunk_len, initial_carry=carry)
        return h_hat, self.readout(jnp.tanh(out))

    def decode(self, z: jax.Array) -> jax.Array:
        """z: [B, D] -> tau_hat [B, N, A] normalised."""
        return self.decode_hidden(z)[1]

    def __call__(self, tau: jax.Array, key: jax.Array) -> dict[str, jax.Array]:
        """A full pass with a reparameterised sample z = mean + exp(logvar / 2) * eps.

        Returns a dict: mean, logvar [B, D], h [B, H], z [B, D], h_hat [B, H], tau_hat [B, N, A].
        """
        mean, logvar, h = self.encode(tau)
        z = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape, mean.dtype)
        h_hat, tau_hat = self.decode_hidden(z)
        return dict(mean=mean, logvar=logvar, h=h, z=z, h_hat=h_hat, tau_hat=tau_hat)


def check_chunk_shape(tau: jax.Array, cfg: VAEConfig, name: str = "tau") -> None:
    """Raise ValueError unless tau is [B, N, A] with cfg's N and A."""
    expected = (cfg.chunk_len, cfg.action_dim)
    if tau.ndim != 3 or tuple(tau.shape[1:]) != expected:
        raise ValueError(
            f"{name}: expected shape [B, {expected[0]}, {expected[1]}], got {tau.shape}"
        )


def init_params(cfg: VAEConfig, key: jax.Array) -> dict:
    """Initial parameters of ``ChunkVAE(cfg)`` (a plain pytree)."""
    tau = jnp.zeros((1, cfg.chunk_len, cfg.action_dim), jnp.float32)
    k_init, k_sample = jax.random.split(key)
    return ChunkVAE(cfg).init(k_init, tau, k_sample)["params"]


def kl_divergence(mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(N(mean, exp(logvar)) || N(0, I)) per item, nats. mean, logvar: [..., D] -> [...]."""
    return 0.5 * jnp.sum(jnp.exp(logvar) + mean**2 - 1.0 - logvar, axis=-1)


def kl_weight(cfg: VAEConfig, step: jax.Array | int) -> jax.Array:
    """gamma * warm-up factor at ``step`` (linear 0 -> 1 over cfg.kl_warmup steps)."""
    if cfg.kl_warmup == 0:
        return jnp.asarray(cfg.gamma, jnp.float32)
    ramp = jnp.clip(jnp.asarray(step, jnp.float32) / cfg.kl_warmup, 0.0, 1.0)
    return cfg.gamma * ramp


def vae_loss(
    params: dict,
    cfg: VAEConfig,
    tau: jax.Array,
    key: jax.Array,
    step: jax.Array | int = 0,
    weights: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The paper's loss on a batch of normalised chunks tau [B, N, A].

    weights: [A] per-dimension weights of the squared reconstruction error (None = ones).
    Returns (loss, metrics) with metrics: loss, recon (weighted mean squared error per element),
    hidden (mean squared error of h_hat per element), kl (nats per chunk, batch mean), kl_weight.
    """
    out = ChunkVAE(cfg).apply({"params": params}, tau, key)
    w = jnp.ones(tau.shape[-1], tau.dtype) if weights is None else weights
    recon = jnp.mean(w * (tau - out["tau_hat"]) ** 2)
    hidden = jnp.mean((out["h"] - out["h_hat"]) ** 2)
    kl = jnp.mean(kl_divergence(out["mean"], out["logvar"]))
    w = kl_weight(cfg, step)
    loss = recon + hidden + w * kl
    return loss, {S.LOSS: loss, S.RECON: recon, S.HIDDEN: hidden, S.KL: kl, S.KL_WEIGHT: w}


def encode_fn(params: dict, cfg: VAEConfig) -> Callable[[jax.Array], tuple[jax.Array, ...]]:
    """tau [B, N, A] -> (mean, logvar [B, D], h [B, H]) with fixed params (pure, jit-able)."""
    model = ChunkVAE(cfg)
    return lambda tau: model.apply({"params": params}, tau, method=ChunkVAE.encode)


def decode_fn(params: dict, cfg: VAEConfig) -> Callable[[jax.Array], jax.Array]:
    """z [B, D] -> tau_hat [B, N, A] normalised, with fixed (frozen) params; pure, jit-able.

    Gradients flow into z (the policy's output) and not into ``params`` unless the caller
    differentiates with respect to them.
    """
    model = ChunkVAE(cfg)
    return lambda z: model.apply({"params": params}, z, method=ChunkVAE.decode)


def reconstruct(params: dict, cfg: VAEConfig, tau: jax.Array) -> jax.Array:
    """decode(encode mean): tau [B, N, A] -> tau_hat [B, N, A], normalised (deterministic)."""
    mean, _, _ = encode_fn(params, cfg)(tau)
    return decode_fn(params, cfg)(mean)
