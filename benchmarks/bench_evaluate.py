"""Closed-loop evaluation throughput: K noisy episodes of Algorithm 1 with the policy in the loop,
MJX (one jit, vmapped over the episodes) against sequential C MuJoCo (a Python loop, the policy
called once per plan through one jitted function), same policy, same task, same run.

    python benchmarks/bench_evaluate.py --episodes 1024 --c-episodes 16 --head latent --paper
prints the device, compile seconds, seconds and episodes/s (and env steps/s) for each backend.
The policy has random weights (throughput does not depend on them).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from dexjax.evaluate.backends import (
    EvalConfig,
    evaluate_c,
    evaluate_mjx,
    make_mjx_episodes,
    make_plan_fn,
)
from dexjax.models.policy import PolicyConfig
from dexjax.models.vae import VAEConfig, init_params
from dexjax.sim.task import EnvConfig
from dexjax.train import policy as tp


def build_policy(head: str, paper: bool) -> tp.TrainedPolicy:
    pc = PolicyConfig.paper(head=head) if paper else PolicyConfig(head=head)
    vcfg = VAEConfig(latent_dim=pc.latent_dim, chunk_len=pc.chunk_len, hidden=256 if paper else 128)
    cfg = tp.PolicyTrainConfig(policy=pc)
    params = tp.init_state(cfg, jax.random.PRNGKey(0)).params
    norm = tp.Normalizer(  # chunks, states, object input (throughput does not depend on them)
        np.zeros(25, np.float32),
        np.ones(25, np.float32),
        np.zeros(25, np.float32),
        np.ones(25, np.float32),
        np.zeros(pc.object_dim, np.float32),
        np.ones(pc.object_dim, np.float32),
    )
    if head == "direct":
        return tp.TrainedPolicy(cfg, params, norm)
    return tp.TrainedPolicy(cfg, params, norm, vcfg, init_params(vcfg, jax.random.PRNGKey(1)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=64, help="MJX episodes (one batch)")
    p.add_argument("--c-episodes", type=int, default=4, help="C MuJoCo episodes (sequential)")
    p.add_argument("--steps", type=int, default=60, help="control steps per episode")
    p.add_argument("--head", choices=("latent", "direct"), default="latent")
    p.add_argument("--paper", action="store_true", help="ACT/paper sizes of the policy")
    p.add_argument("--noise", type=float, default=1.0)
    p.add_argument("--skip-mjx", action="store_true")
    args = p.parse_args()

    policy = build_policy(args.head, args.paper)
    env_cfg = EnvConfig(episode_len=args.steps)
    print(
        f"device: {jax.devices()[0]} ({jax.default_backend()}); head {args.head}, "
        f"{'paper' if args.paper else 'default'} sizes, {args.steps} steps/episode, "
        f"noise {args.noise}"
    )
    rows = []
    if not args.skip_mjx:
        ev = EvalConfig(
            episodes=args.episodes, noise=args.noise, backend="mjx", batch=args.episodes
        )
        fn = make_mjx_episodes(policy, env_cfg, ev)
        t0 = time.perf_counter()
        evaluate_mjx(policy, env_cfg, ev, episodes_fn=fn)  # compile + first run
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = evaluate_mjx(policy, env_cfg, dataclasses.replace(ev, seed=1), episodes_fn=fn)
        s = time.perf_counter() - t0
        rows.append(("mjx", len(out), s, compile_s))
    ev = EvalConfig(episodes=args.c_episodes, noise=args.noise, backend="c")
    plan = jax.jit(make_plan_fn(policy))
    evaluate_c(policy, env_cfg, dataclasses.replace(ev, episodes=1), plan_fn=plan)  # compile
    t0 = time.perf_counter()
    out = evaluate_c(policy, env_cfg, ev, plan_fn=plan)
    rows.append(("c", len(out), time.perf_counter() - t0, float("nan")))
    for name, k, s, c in rows:
        print(
            f"{name:>4}: {k} episodes in {s:.2f} s = {k / s:.1f} episodes/s, "
            f"{k * args.steps / s:.0f} env steps/s (compile+first run {c:.1f} s)"
        )
    if len(rows) == 2:
        (_, k1, s1, _), (_, k2, s2, _) = rows
        print(
            f"seconds for 1024 episodes: mjx {1024 * s1 / k1:.1f} (batch {k1}), "
            f"sequential C {1024 * s2 / k2:.1f} (extrapolated from {k2})"
        )


if __name__ == "__main__":
    main()
