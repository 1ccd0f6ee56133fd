"""A study's closed-loop evaluation: S seeds x C noise levels x K episodes, in the same run three
ways, same policy, same task:

- study (ours): dexjax.evaluate.study.evaluate_study, one compiled MJX program for every seed and
  noise level (noise an argument), in calls of --batch episodes (default all S*C*K in one call);
- evaluate_one_program: bench_evaluate's path, make_mjx_episodes on one seed's policy at one
  noise level, one call of the same total batch S*C*K (the throughput bench_evaluate reports);
- study_per_seed_noise: the old study path, as EpochEvaluator evaluates each seed:
  evaluate_mjx with cached_mjx_episodes per seed per noise level (one compile per noise level,
  the noise baked in) in batches of --old-batch.

    python benchmarks/bench_study.py --seeds 3 --noise 0 1 --episodes 256 --paper --head latent

prints each path's compile seconds (its first call, compile + one run) and its episodes/s after
compiling as soon as it is measured, then one JSON line (benchmarks/common.py): ours = study
episodes/s, the two others as baselines, settings.ratios = ours / each. The seeds share one set
of random weights stacked S times (throughput does not depend on the values). Accuracy: each
path's mean final distance and success rate, and the largest difference between the study's
rows and the old path's (the same episodes: float32 rounding only). --tiny: a small policy for a
CPU smoke run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_evaluate import build_policy
from common import physics_config, print_result, random_policy

from dexjax import schema as S
from dexjax.evaluate.backends import (
    EvalConfig,
    cached_mjx_episodes,
    evaluate_mjx,
    make_mjx_episodes,
)
from dexjax.evaluate.study import evaluate_study, make_study_episodes
from dexjax.models.policy import PolicyConfig
from dexjax.models.vae import VAEConfig
from dexjax.sim.task import EnvConfig
from dexjax.train.policy_config import PolicyTrainConfig

TINY = {"past_len": 3, "shift": 2, "chunk_len": 6, "execute": 2, "latent_dim": 4, "d_model": 16,
        "heads": 2, "ff": 16, "enc_layers": 1, "dropout": 0.0}


def make_policy(head: str, paper: bool, tiny: bool):
    """Random weights at bench_evaluate's sizes (default or --paper), or tiny ones (--tiny)."""
    if not tiny:
        return build_policy(head, paper)
    pc = PolicyConfig(head=head, **TINY)
    vcfg = VAEConfig(latent_dim=pc.latent_dim, chunk_len=pc.chunk_len, hidden=16, mlp=(16,))
    return random_policy(PolicyTrainConfig(policy=pc), vcfg if head == "latent" else None)


def stack_seeds(policy, num: int):
    """The policy with its params stacked ``num`` times along a new leading seed axis."""
    return dataclasses.replace(policy, params=jax.tree.map(lambda x: jnp.stack([x] * num),
                                                           policy.params))


def timed(fn):
    """(fn(), seconds)."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def study_path(policy, seeds, env_cfg, ev, noise):
    """ours: (rows per seed, compile + first call s, timed s) of the one study program."""
    fn = make_study_episodes(policy, env_cfg, ev)
    _, first = timed(lambda: evaluate_study(policy, seeds, env_cfg, ev, noise, episodes_fn=fn))
    rows, s = timed(lambda: evaluate_study(policy, seeds, env_cfg, ev, noise, episodes_fn=fn))
    return rows, first, s


def one_program_path(policy, env_cfg, ev, total):
    """bench_evaluate's: one seed, one noise level, one call of ``total`` episodes."""
    ev = dataclasses.replace(ev, episodes=total, batch=total, noise=1.0)
    fn = make_mjx_episodes(policy, env_cfg, ev)
    _, first = timed(lambda: evaluate_mjx(policy, env_cfg, ev, episodes_fn=fn))
    rows, s = timed(lambda: evaluate_mjx(policy, env_cfg, dataclasses.replace(ev, seed=ev.seed + 1),
                                         episodes_fn=fn))
    return rows, first, s


def old_study_path(single, seeds, env_cfg, ev, noise, batch):
    """EpochEvaluator's: evaluate_mjx per seed per noise level with the noise-keyed cached
    program, in batches of ``batch``; the first pass compiles (one program per noise level)."""
    def one_pass():
        out = []
        for seed in seeds:
            out.append([])
            for n in noise:
                cfg = dataclasses.replace(ev, noise=float(n), seed=seed, batch=batch)
                out[-1] += evaluate_mjx(single, env_cfg, cfg, f"noise{n:g}",
                                        episodes_fn=cached_mjx_episodes(single, env_cfg, cfg))
        return out

    _, first = timed(one_pass)
    rows, s = timed(one_pass)
    return rows, first, s


def _accuracy(rows: list[dict]) -> dict:
    return {"mean_final_dist_m": float(np.nanmean([r[S.FINAL_DIST] for r in rows])),
            "success_rate": float(np.mean([r[S.SUCCESS] for r in rows])), "episodes": len(rows)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=3, help="S seeds trained together")
    p.add_argument("--noise", type=float, nargs="+", default=[0.0, 1.0], help="C noise levels")
    p.add_argument("--episodes", type=int, default=256, help="K episodes per seed and noise")
    p.add_argument("--batch", type=int, default=0,
                   help="study episodes per compiled call (0: all S*C*K in one call)")
    p.add_argument("--old-batch", type=int, default=256,
                   help="the old path's batch (EvalConfig.batch of a study)")
    p.add_argument("--steps", type=int, default=60, help="control steps per episode")
    p.add_argument("--head", choices=("latent", "direct"), default="latent")
    sizes = p.add_mutually_exclusive_group()
    sizes.add_argument("--paper", action="store_true", help="ACT/paper sizes of the policy")
    sizes.add_argument("--tiny", action="store_true", help="a tiny policy (CPU smoke run)")
    p.add_argument("--physics", default="default",
                   help="EnvConfig physics settings for every path, e.g. iterations=2")
    args = p.parse_args()
    seeds = list(range(args.seeds))
    total = args.seeds * len(args.noise) * args.episodes
    size_name = "paper" if args.paper else "tiny" if args.tiny else "default"

    single = make_policy(args.head, args.paper, args.tiny)
    stacked = stack_seeds(single, args.seeds)
    env_cfg = physics_config(args.physics, EnvConfig(episode_len=args.steps))
    ev = EvalConfig(episodes=args.episodes, backend="mjx", batch=args.batch or total)
    print(f"device: {jax.devices()[0]} ({jax.default_backend()}), {os.cpu_count()} CPU cores; "
          f"head {args.head}, {size_name} sizes, {args.seeds} seeds x noise {args.noise} x "
          f"{args.episodes} episodes = {total}, {args.steps} steps/episode, physics "
          f"{args.physics}", flush=True)
    paths = {
        "study": lambda: study_path(stacked, seeds, env_cfg, ev, args.noise),
        "evaluate_one_program": lambda: one_program_path(single, env_cfg, ev, total),
        "study_per_seed_noise": lambda: old_study_path(single, seeds, env_cfg, ev, args.noise,
                                                       args.old_batch),
    }
    results = {}  # name -> (rows, first-call s, timed s)
    for name, run in paths.items():
        rows, first, s = run()
        flat = [r for part in rows for r in part] if isinstance(rows[0], list) else rows
        results[name] = (flat, first, s)
        print(f"{name:>22}: {len(flat)} episodes in {s:.2f} s = {len(flat) / s:.1f} episodes/s, "
              f"{len(flat) * args.steps / s:.0f} env steps/s (compile + first call {first:.1f} s)",
              flush=True)
    rates = {name: len(rows) / s for name, (rows, _, s) in results.items()}
    ours = rates.pop("study")
    ratios = {name: ours / r for name, r in rates.items()}
    for name, r in ratios.items():
        print(f"study / {name}: {r:.2f}x", flush=True)
    study_rows, old_rows = results["study"][0], results["study_per_seed_noise"][0]
    dist = np.asarray([[a[S.FINAL_DIST], b[S.FINAL_DIST]] for a, b in zip(study_rows, old_rows)])
    print_result(
        "study",
        ours,
        rates,
        accuracy={**{name: _accuracy(rows) for name, (rows, _, _) in results.items()},
                  "study_vs_per_seed_noise": {
                      "max_abs_final_dist_diff_m": float(np.nanmax(np.abs(dist[:, 0] - dist[:, 1]))),
                      "success_mismatches": sum(a[S.SUCCESS] != b[S.SUCCESS]
                                                for a, b in zip(study_rows, old_rows))}},
        settings={
            "unit": "episodes/s",
            "ratios": ratios,
            "compile_and_first_call_s": {name: f for name, (_, f, _) in results.items()},
            "seeds": args.seeds,
            "noise_levels": args.noise,
            "episodes_per_seed_noise": args.episodes,
            "total_episodes": total,
            "study_batch": ev.batch,
            "old_batch": args.old_batch,
            "steps": args.steps,
            "head": args.head,
            "sizes": size_name,
            "physics": args.physics,
        },
    )


if __name__ == "__main__":
    main()
