"""Benchmark: VAE training throughput (windows/s) of the JAX/Flax chunk VAE against the same
network in PyTorch (torch.nn.LSTM, cuDNN on a GPU), in the same run, on the same device kind.

Both train on synthetic normalised windows [B, N, 25] already on the device (the JAX version
gathers its batches from one frame array with window starts, as in dexjax.train.vae_data, and turns
each window into the anchor frame, VAEConfig's default chunk_frame; the PyTorch version indexes a
tensor of frames the same way, without the frame change). The epoch time over 3M windows is
extrapolated from the measured throughput, not measured.

Baselines, where torch is importable (skipped with a note otherwise, or with --no-torch):
- pytorch_<device>: the same network as a torch.nn.Module, eager (cuDNN LSTM on a GPU);
- pytorch_compile_<device>: the same module through torch.compile (default mode), compiled on
  its warm-up steps before the clock; if compiling or running it fails, the JSON line holds the
  error instead of a number.
Accuracy: the parameter counts of both networks (torch's LSTM has two bias vectors per gate where
flax's has one: 4 H more per LSTM). Ends with one JSON line (benchmarks/common.py): ours = JAX
windows/s at the last batch size, every batch size in settings.

    python benchmarks/bench_vae.py --batch-sizes 256 1024 4096 --steps 50
    python benchmarks/bench_vae.py --no-torch          # JAX only
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import print_result

from dexjax import schema as S
from dexjax.models.vae import VAEConfig, init_params
from dexjax.train.vae_config import TrainConfig
from dexjax.train.vae_data import VAEData
from dexjax.train.vae_loop import init_state, make_update

EPOCH_WINDOWS = 3_000_000


def jax_throughput(cfg: VAEConfig, batch: int, steps: int, frames: int, block: int) -> float:
    """Windows/s of ``block`` jitted update steps per call (lax.scan), after a warm-up call."""
    tcfg = TrainConfig(steps=max(steps * 10, 100), batch_size=batch, warmup_steps=1)
    rng = np.random.default_rng(0)
    data = VAEData(
        frames=jnp.asarray(rng.normal(size=(frames, cfg.action_dim)), jnp.float32),
        train_starts=jnp.arange(frames - cfg.chunk_len - 1, dtype=jnp.int32),  # N + 1 frames
        val_starts=jnp.arange(8, dtype=jnp.int32),
        mean=jnp.zeros(cfg.action_dim),
        std=jnp.ones(cfg.action_dim),
        state_mean=jnp.zeros(cfg.action_dim),
        state_std=jnp.ones(cfg.action_dim),
    )
    update = make_update(cfg, tcfg)

    @jax.jit
    def run(state, data):
        state, m = jax.lax.scan(lambda s, _: update(s, data), state, None, block)
        return state, m[S.LOSS][-1]

    state = init_state(cfg, tcfg, jax.random.PRNGKey(0))
    state, loss = run(state, data)
    loss.block_until_ready()
    calls = max(1, steps // block)
    t0 = time.perf_counter()
    for _ in range(calls):
        state, loss = run(state, data)
    loss.block_until_ready()
    return calls * block * batch / (time.perf_counter() - t0)


def torch_vae(cfg: VAEConfig, device: str):
    """The same VAE as a torch.nn.Module on ``device``: LSTM encoder, MLPs, LSTM decoder seeded by
    h_hat; ``module(tau [B, N, A])`` -> the loss. Seeded (torch.manual_seed(0))."""
    import torch
    from torch import nn

    class TorchVAE(nn.Module):
        def __init__(self, c: VAEConfig):
            super().__init__()
            self.c = c
            self.enc = nn.LSTM(c.action_dim, c.hidden, batch_first=True)
            self.post = _mlp(c.hidden, (*c.mlp, 2 * c.latent_dim))
            self.to_h = _mlp(c.latent_dim, (*c.mlp, c.hidden))
            self.dec = nn.LSTM(c.hidden, c.hidden, batch_first=True)
            self.out = nn.Linear(c.hidden, c.action_dim)

        def forward(self, tau):
            _, (h_last, _) = self.enc(tau)
            h = torch.tanh(h_last[0])
            mean, logvar = self.post(h).chunk(2, dim=-1)
            z = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean)
            h_hat = torch.tanh(self.to_h(z))
            inputs = h_hat[:, None, :].expand(-1, self.c.chunk_len, -1).contiguous()
            out, _ = self.dec(inputs, (h_hat[None].contiguous(), torch.zeros_like(h_hat)[None]))
            tau_hat = self.out(torch.tanh(out))
            kl = 0.5 * (logvar.exp() + mean**2 - 1 - logvar).sum(-1).mean()
            return ((tau - tau_hat) ** 2).mean() + ((h - h_hat) ** 2).mean() + self.c.gamma * kl

    def _mlp(n_in, sizes):
        layers = []
        for i, s in enumerate(sizes):
            layers.append(nn.Linear(n_in, s))
            if i < len(sizes) - 1:
                layers.append(nn.ReLU())
            n_in = s
        return nn.Sequential(*layers)

    torch.manual_seed(0)
    return TorchVAE(cfg).to(device)


def torch_throughput(cfg: VAEConfig, batch: int, steps: int, frames: int, device: str,
                     compiled: bool = False) -> float | str:
    """Windows/s of ``torch_vae`` trained with AdamW (eager, or through torch.compile when
    ``compiled``: then a failure to compile or run is returned as a string)."""
    import torch

    model = torch_vae(cfg, device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    x = torch.randn(frames, cfg.action_dim, device=device)
    offsets = torch.arange(cfg.chunk_len, device=device)
    loss_fn = torch.compile(model) if compiled else model

    def step():
        starts = torch.randint(0, frames - cfg.chunk_len, (batch,), device=device)
        tau = x[starts[:, None] + offsets]
        loss = loss_fn(tau)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return loss

    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def timed() -> float:
        for _ in range(3):  # warm-up; torch.compile compiles here
            step()
        sync()
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        sync()
        return steps * batch / (time.perf_counter() - t0)

    if not compiled:
        return timed()
    try:
        return timed()
    except Exception as e:  # noqa: BLE001 - a baseline that cannot run is recorded, not fatal
        return f"torch.compile failed: {type(e).__name__}: {str(e)[:300]}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[256])
    p.add_argument("--steps", type=int, default=20, help="timed steps per measurement")
    p.add_argument("--block", type=int, default=10, help="JAX steps per jitted call (lax.scan)")
    p.add_argument("--frames", type=int, default=100_000, help="synthetic frames on the device")
    p.add_argument("--hidden", type=int, default=VAEConfig.hidden)
    p.add_argument("--latent-dim", type=int, default=VAEConfig.latent_dim)
    p.add_argument("--chunk-len", type=int, default=VAEConfig.chunk_len)
    p.add_argument("--no-torch", action="store_true")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile baseline")
    p.add_argument(
        "--torch-threads", type=int, default=0, help="CPU threads for torch (0: default)"
    )
    args = p.parse_args(argv)
    cfg = dataclasses.replace(
        VAEConfig(),
        hidden=args.hidden,
        mlp=(args.hidden,),
        latent_dim=args.latent_dim,
        chunk_len=args.chunk_len,
    )
    dev = jax.devices()[0]
    print(
        f"JAX {jax.__version__} device: {dev.platform} {dev.device_kind} | VAE D={cfg.latent_dim} "
        f"N={cfg.chunk_len} H={cfg.hidden} mlp={cfg.mlp}"
    )
    jax_params = jax.tree.leaves(init_params(cfg, jax.random.PRNGKey(0)))
    accuracy = {"params_jax": int(sum(x.size for x in jax_params))}
    torch_dev, notes, torch_info = None, {}, {}
    if args.no_torch:
        notes["pytorch"] = "skipped: --no-torch"
    elif importlib.util.find_spec("torch") is None:
        notes["pytorch"] = "skipped: torch not importable (pip install torch)"
    else:
        import torch

        if args.torch_threads:
            torch.set_num_threads(args.torch_threads)
        torch_dev = "cuda" if torch.cuda.is_available() else "cpu"
        name = (
            torch.cuda.get_device_name()
            if torch_dev == "cuda"
            else f"cpu ({torch.get_num_threads()} threads)"
        )
        torch_info = {"torch": torch.__version__, "torch_device": name}
        if torch_dev == "cuda":
            torch_info["cudnn"] = torch.backends.cudnn.version()
        print(f"PyTorch {torch.__version__} device: {torch_dev} {name}"
              + (f", cuDNN {torch_info['cudnn']}" if torch_dev == "cuda" else ""))
        accuracy["params_torch"] = sum(x.numel() for x in torch_vae(cfg, "cpu").parameters())
    names = {} if torch_dev is None else {f"pytorch_{torch_dev}": False}  # name -> compiled
    if torch_dev is not None and not args.no_compile:
        names[f"pytorch_compile_{torch_dev}"] = True
    print(f"{'batch':>7} {'jax win/s':>12} " + " ".join(f"{n:>24}" for n in names)
          + f" {'jax epoch 3M (s, extrapolated)':>31}")
    per_batch = {}
    for b in args.batch_sizes:
        j = jax_throughput(cfg, b, args.steps, args.frames, args.block)
        base = {n: torch_throughput(cfg, b, args.steps, args.frames, torch_dev, compiled=c)
                for n, c in names.items()}
        per_batch[b] = (j, base)
        cells = [f"{v:>12.0f} ({j / v:5.2f}x)" if isinstance(v, float) else f"{'failed':>24}"
                 for v in base.values()]
        print(f"{b:>7} {j:>12.0f} " + " ".join(f"{c:>24}" for c in cells)
              + f" {EPOCH_WINDOWS / j:>31.1f}", flush=True)
        for n, v in base.items():
            if isinstance(v, str):
                print(f"  {n}: {v}")
    last = args.batch_sizes[-1]
    ours, baselines = per_batch[last]
    print_result(
        "vae",
        ours,
        {**baselines, **notes},
        accuracy=accuracy,
        settings={
            "unit": "windows/s (training)",
            "batch": last,
            "per_batch": {str(b): {"jax": j, **base} for b, (j, base) in per_batch.items()},
            "epoch_3m_s_extrapolated": EPOCH_WINDOWS / ours,
            "hidden": cfg.hidden,
            "latent_dim": cfg.latent_dim,
            "chunk_len": cfg.chunk_len,
            "steps": args.steps,
            "block": args.block,
            "frames": args.frames,
            "jax": jax.__version__,
            **torch_info,
        },
    )


if __name__ == "__main__":
    main()
