"""Closed-loop evaluation throughput: K noisy episodes of Algorithm 1 with the policy in the loop,
MJX (one jit, vmapped over the episodes) against C MuJoCo run sequentially (a Python loop, the
policy called once per plan through one jitted function) and on a process pool using every core
(``evaluate_c`` in each of --pool-workers processes, default os.cpu_count(), the episodes split
across them), same policy, same task, same run.

    python benchmarks/bench_evaluate.py --episodes 1024 --c-episodes 16 --pool-episodes 64 \
        --head latent --paper

prints the device, compile seconds, seconds and episodes/s (and env steps/s) for each backend,
then one JSON line (benchmarks/common.py): ours = MJX episodes/s, baselines c_sequential and
c_pool_<workers>, their ratios in settings.ratios. The policy has random weights (throughput does
not depend on them).

- c_sequential: this process; its jitted plan runs on JAX's default device (the GPU on a GPU
  host), plan function compiled before the clock.
- c_pool_<W>: W spawned processes, each with JAX on the CPU and one XLA thread (W processes share
  the W cores), its own CEnv and jitted plan, compiled and run for one warm-up episode before
  the clock; worker w evaluates its share of the episodes with seed ``--seed + 1 + w``
  (dexjax.evaluate.backends.c_seed), so the pool's episodes are draws of the same conditions,
  not the sequential run's episodes.
Accuracy: each backend's mean final distance and success rate (the same task and noise; with
random weights a sanity check, not a comparison of policies). ``--physics`` sets EnvConfig's physics
fields (benchmarks/common.physics_config) for every backend alike.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor

import jax
import numpy as np
from common import physics_config, print_result, random_policy

from dexjax import schema as S
from dexjax.evaluate.backends import (
    EvalConfig,
    evaluate_c,
    evaluate_mjx,
    make_mjx_episodes,
    make_plan_fn,
)
from dexjax.models.policy import PolicyConfig
from dexjax.models.vae import VAEConfig
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig
from dexjax.train.policy_checkpoint import TrainedPolicy
from dexjax.train.policy_config import PolicyTrainConfig


def build_policy(head: str, paper: bool) -> TrainedPolicy:
    """Random weights at the default or the paper's (ACT's, PolicyConfig.paper) sizes."""
    pc = PolicyConfig.paper(head=head) if paper else PolicyConfig(head=head)
    vcfg = VAEConfig(latent_dim=pc.latent_dim, chunk_len=pc.chunk_len, hidden=256 if paper else 128)
    return random_policy(PolicyTrainConfig(policy=pc), vcfg if head == "latent" else None)


_WORKER: dict = {}


def _init_worker(policy, env_cfg, ev: EvalConfig, ready) -> None:
    """Pool initializer: this worker's CEnv and jitted plan, one warm-up episode (compiles the
    plan), then wait for every worker (``ready``: a Barrier)."""
    env_cfg = dataclasses.replace(env_cfg, noise_scale=float(ev.noise))
    _WORKER.update(policy=policy, env_cfg=env_cfg, ev=ev, env=CEnv(env_cfg),
                   plan=jax.jit(make_plan_fn(policy)))
    _worker_episodes((0, 1))
    ready.wait()


def _worker_episodes(job: tuple[int, int]) -> list[dict]:
    """job (worker w, episodes k) -> the rows of k episodes with seed ev.seed + 1 + w."""
    w, k = job
    ev = dataclasses.replace(_WORKER["ev"], episodes=k, seed=_WORKER["ev"].seed + 1 + w)
    return evaluate_c(_WORKER["policy"], _WORKER["env_cfg"], ev, env=_WORKER["env"],
                      plan_fn=_WORKER["plan"])


def _noop(_) -> None:
    return None


def split(episodes: int, workers: int) -> list[int]:
    """Episodes per worker, as even as possible (the first ones get one more), zeros dropped."""
    base, extra = divmod(episodes, workers)
    return [base + (w < extra) for w in range(workers) if base + (w < extra)]


@contextlib.contextmanager
def _cpu_children():
    """Processes started inside see JAX on the CPU with one XLA thread (their environment is
    read when they import jax; this process's JAX is already up and keeps its device)."""
    keep = {k: os.environ.get(k) for k in ("JAX_PLATFORMS", "XLA_FLAGS")}
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["XLA_FLAGS"] = (f"{keep['XLA_FLAGS'] or ''} --xla_cpu_multi_thread_eigen=false "
                               "intra_op_parallelism_threads=1")
    try:
        yield
    finally:
        for k, v in keep.items():
            if v is None:
                os.environ.pop(k)
            else:
                os.environ[k] = v


def evaluate_pool(policy, env_cfg, ev: EvalConfig, workers: int) -> tuple[list[dict], float]:
    """ev.episodes C-MuJoCo episodes over ``workers`` warm processes -> (rows, seconds)."""
    ctx = multiprocessing.get_context("spawn")  # forking a process that runs JAX is unsafe
    on_host = dataclasses.replace(  # numpy arrays: a worker must not unpickle device arrays
        policy, **{k: jax.device_get(getattr(policy, k))
                   for k in ("params", "norm", "decoder_params")})
    shares = split(ev.episodes, workers)
    ready = ctx.Barrier(workers, timeout=900)  # a worker that fails does not hang the rest
    with _cpu_children(), ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                              initargs=(on_host, env_cfg, ev, ready)) as pool:
        list(pool.map(_noop, range(workers)))  # every worker started, compiled and warm
        t0 = time.perf_counter()
        parts = list(pool.map(_worker_episodes, list(enumerate(shares))))
        seconds = time.perf_counter() - t0
    return [r for part in parts for r in part], seconds


def _accuracy(rows: list[dict]) -> dict:
    return {"mean_final_dist_m": float(np.nanmean([r[S.FINAL_DIST] for r in rows])),
            "success_rate": float(np.mean([r[S.SUCCESS] for r in rows])), "episodes": len(rows)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=64, help="MJX episodes (one batch)")
    p.add_argument("--c-episodes", type=int, default=4, help="C MuJoCo episodes (sequential)")
    p.add_argument("--pool-episodes", type=int, default=0,
                   help="C MuJoCo episodes on the pool (default 2 per worker; < 0: skip)")
    p.add_argument("--pool-workers", type=int, default=0, help="pool processes (0: cpu_count)")
    p.add_argument("--steps", type=int, default=60, help="control steps per episode")
    p.add_argument("--head", choices=("latent", "direct"), default="latent")
    p.add_argument("--paper", action="store_true", help="ACT/paper sizes of the policy")
    p.add_argument("--noise", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-mjx", action="store_true")
    p.add_argument("--physics", default="default",
                   help="EnvConfig physics settings for every backend, e.g. iterations=2")
    args = p.parse_args()
    workers = args.pool_workers or os.cpu_count()
    pool_episodes = args.pool_episodes or 2 * workers

    policy = build_policy(args.head, args.paper)
    env_cfg = physics_config(args.physics, EnvConfig(episode_len=args.steps))
    print(
        f"device: {jax.devices()[0]} ({jax.default_backend()}), {os.cpu_count()} CPU cores; head "
        f"{args.head}, {'paper' if args.paper else 'default'} sizes, {args.steps} steps/episode, "
        f"noise {args.noise}, physics {args.physics}"
    )
    rows = {}  # name -> (episode rows, seconds, compile s)
    if not args.skip_mjx:
        ev = EvalConfig(episodes=args.episodes, noise=args.noise, backend="mjx",
                        batch=args.episodes, seed=args.seed)
        fn = make_mjx_episodes(policy, env_cfg, ev)
        t0 = time.perf_counter()
        evaluate_mjx(policy, env_cfg, ev, episodes_fn=fn)  # compile + first run
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = evaluate_mjx(policy, env_cfg, dataclasses.replace(ev, seed=args.seed + 1),
                           episodes_fn=fn)
        rows["mjx"] = (out, time.perf_counter() - t0, compile_s)
    ev = EvalConfig(episodes=args.c_episodes, noise=args.noise, backend="c", seed=args.seed)
    plan = jax.jit(make_plan_fn(policy))
    t0 = time.perf_counter()
    evaluate_c(policy, env_cfg, dataclasses.replace(ev, episodes=1), plan_fn=plan)  # compile
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = evaluate_c(policy, env_cfg, ev, plan_fn=plan)
    rows["c_sequential"] = (out, time.perf_counter() - t0, compile_s)
    if pool_episodes > 0:
        t0 = time.perf_counter()
        out, s = evaluate_pool(policy, env_cfg, dataclasses.replace(ev, episodes=pool_episodes),
                               workers)
        rows[f"c_pool_{workers}"] = (out, s, time.perf_counter() - t0 - s)
    rates = {}
    for name, (out, s, c) in rows.items():
        rates[name] = len(out) / s
        print(
            f"{name:>14}: {len(out)} episodes in {s:.2f} s = {rates[name]:.2f} episodes/s, "
            f"{len(out) * args.steps / s:.0f} env steps/s (start/compile+first run {c:.1f} s)"
        )
    ours = rates.pop("mjx", None)
    ratios = {name: ours / r for name, r in rates.items()} if ours else {}
    for name, r in ratios.items():
        print(f"mjx / {name}: {r:.1f}x; 1024 episodes: mjx {1024 / ours:.1f} s, {name} "
              f"{1024 / rates[name]:.1f} s (extrapolated from {len(rows[name][0])})")
    print_result(
        "evaluate",
        ours,
        rates,
        accuracy={name: _accuracy(out) for name, (out, _, _) in rows.items()},
        settings={
            "unit": "episodes/s",
            "ratios": ratios,
            "episodes": {name: len(out) for name, (out, _, _) in rows.items()},
            "compile_or_start_s": {name: c for name, (_, _, c) in rows.items()},
            "batch": args.episodes,
            "steps": args.steps,
            "head": args.head,
            "sizes": "paper (PolicyConfig.paper, VAE hidden 256)" if args.paper else "default",
            "noise": args.noise,
            "physics": args.physics,
            "pool_workers": workers,
            "pool_plan_device": "cpu, 1 XLA thread per process",
            "sequential_plan_device": jax.default_backend(),
            **({"notes": "MJX skipped (--skip-mjx): no ours"} if ours is None else {}),
        },
    )


if __name__ == "__main__":
    main()
