"""Latency of one plan on the CPU at batch 1 (the real-robot loop runs at 30 Hz and plans every
H frames): what the closed loop computes before executing a chunk, jitted, against the same
function run eagerly (flax apply without jax.jit, what a user who never wraps it would run).

    JAX_PLATFORMS=cpu python benchmarks/bench_policy_latency.py
    JAX_PLATFORMS=cpu python benchmarks/bench_policy_latency.py --sizes act --heads latent \
        --calls 2000

One plan, as dexjax.evaluate.rollout's ``one_plan`` makes it: the states the plan is made from
(dexjax.spaces.plan_states: the "estimate" from the sensed and commanded buffers, or the sensed
states), then ``dexjax.evaluate.backends.make_plan_fn``: normalise, policy forward, for the
latent head the frozen VAE decoder, un-normalise and turn the chunk back into world actions.
Inputs are numpy arrays (as the robot loop passes them) and the timed call ends with the chunk
as a numpy array, so host-device copies count.

Sizes (policy, VAE):
- default: ``quickstart_config("default")`` (E 128, ff 512, 2 encoder layers; VAE hidden 64);
- quickstart-paper: ``quickstart_config("paper")`` (E 256, ff 1024; VAE hidden 256);
- act: ``PolicyConfig.paper()`` (ACT's E 512, ff 3200, 8 heads, 4 encoder layers, FACTS.md 4;
  bench_evaluate.py --paper) with the paper preset's VAE (hidden 256).
Weights are random (``init_state`` / the VAE's ``init_params``): latency does not depend on them.

Per size and head: median and p99 of --calls timed calls after --warmup calls, plans/s
(calls / total time), the jit compile time, and the same for eager on --eager-calls calls;
accuracy: the largest |jitted - eager| over the chunk (m or rad). Goal: median and p99 <= 2 ms.
XLA's CPU thread pool is left as it is (XLA_FLAGS, recorded in settings); on a loaded machine
``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"`` can be
faster (one run here: quickstart-paper latent 17.6 -> 6.6 ms median).
Ends with one JSON line (benchmarks/common.py): ours = jitted plans/s of the last size's first
head, the baseline its eager twin; every size and head in settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import numpy as np
from common import print_result, random_policy

from dexjax.evaluate.backends import make_plan_fn
from dexjax.models.policy import PolicyConfig
from dexjax.presets import quickstart_config
from dexjax.sim.task import EnvConfig, cube_default, load_task_mjmodel, start_action, task_ids
from dexjax.spaces import plan_states

SIZES = ("default", "quickstart-paper", "act")
HEADS = ("latent", "direct")
GOAL_S = 2e-3


def configs(size: str, head: str):
    """-> (PolicyTrainConfig, VAEConfig or None) of ``size`` (SIZES) with ``head``."""
    if size not in SIZES:
        raise ValueError(f"size is {size!r}; expected one of {SIZES}")
    qc = quickstart_config("default" if size == "default" else "paper")
    pol = PolicyConfig.paper() if size == "act" else qc.policy_train.policy
    train = dataclasses.replace(qc.policy_train, policy=dataclasses.replace(pol, head=head))
    return train, (qc.vae if head == "latent" else None)


def make_plan(policy):
    """plan(sensed [L, A], commanded [L, A], object_pose [7], pad [L]) -> tau [N, A] world
    actions: rollout's one_plan before it executes the chunk."""
    pc, plan_fn = policy.cfg.policy, make_plan_fn(policy)

    def plan(sensed, commanded, object_pose, pad):
        return plan_fn(plan_states(sensed, commanded, pc.state_source), object_pose, pad)

    return plan


def plan_inputs(pc: PolicyConfig, seed: int = 0):
    """(sensed [L, A], commanded [L, A], object_pose [7], pad [L]) numpy: the task's start pose
    with 1 mrad / 1 mm of jitter per frame, the cube at rest, a full buffer."""
    env_cfg = EnvConfig()
    m = load_task_mjmodel(env_cfg)
    ids = task_ids(m)
    start = np.asarray(start_action(m, ids, env_cfg), np.float32)
    rng = np.random.default_rng(seed)
    sensed = start + rng.normal(0, 1e-3, (pc.past_len, start.size)).astype(np.float32)
    commanded = np.tile(start, (pc.past_len, 1))
    obj = np.asarray(cube_default(m, ids), np.float32)
    return sensed, commanded, obj, np.zeros(pc.past_len, bool)


def time_calls(fn, args, calls: int, warmup: int) -> np.ndarray:
    """Seconds [calls] of ``np.asarray(fn(*args))`` each (block_until_ready), after ``warmup``
    untimed calls."""
    for _ in range(warmup):
        np.asarray(jax.block_until_ready(fn(*args)))
    out = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        np.asarray(jax.block_until_ready(fn(*args)))
        out[i] = time.perf_counter() - t0
    return out


def summary(seconds: np.ndarray) -> dict:
    """Median, p99 (ms) and plans/s of per-call seconds."""
    return {
        "median_ms": 1e3 * float(np.median(seconds)),
        "p99_ms": 1e3 * float(np.percentile(seconds, 99)),
        "plans_per_s": len(seconds) / float(seconds.sum()),
        "calls": len(seconds),
    }


def bench_one(size: str, head: str, calls: int, warmup: int, eager_calls: int) -> dict:
    """One size and head: jitted and eager latency, compile seconds, |jit - eager| max."""
    train, vae = configs(size, head)
    plan = make_plan(random_policy(train, vae))
    args = plan_inputs(train.policy)
    jitted = jax.jit(plan)
    t0 = time.perf_counter()
    tau_jit = np.asarray(jax.block_until_ready(jitted(*args)))
    compile_s = time.perf_counter() - t0
    jit = summary(time_calls(jitted, args, calls, warmup))
    eager = summary(time_calls(plan, args, eager_calls, min(warmup, 2)))
    tau_eager = np.asarray(plan(*args))
    pc = train.policy
    return {
        "size": size,
        "head": head,
        "policy": {k: getattr(pc, k) for k in ("d_model", "ff", "heads", "enc_layers",
                                               "dec_layers", "past_len", "chunk_len")},
        "vae_hidden": None if vae is None else vae.hidden,
        "compile_s": compile_s,
        "jit": jit,
        "eager": eager,
        "max_abs_jit_minus_eager": float(np.max(np.abs(tau_jit - tau_eager))),
        "meets_goal": jit["median_ms"] <= 1e3 * GOAL_S and jit["p99_ms"] <= 1e3 * GOAL_S,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="+", choices=SIZES, default=list(SIZES))
    p.add_argument("--heads", nargs="+", choices=HEADS, default=list(HEADS))
    p.add_argument("--calls", type=int, default=1000, help="timed jitted calls per case")
    p.add_argument("--eager-calls", type=int, default=10, help="timed eager calls per case")
    p.add_argument("--warmup", type=int, default=20, help="untimed calls before timing")
    args = p.parse_args(argv)
    if jax.default_backend() != "cpu":
        print(f"note: JAX runs on {jax.default_backend()}; this benchmark is for the CPU "
              "(JAX_PLATFORMS=cpu)")
    rows = []
    for size in args.sizes:
        for head in args.heads:
            r = bench_one(size, head, args.calls, args.warmup, args.eager_calls)
            rows.append(r)
            j, e = r["jit"], r["eager"]
            ratio = j["plans_per_s"] / e["plans_per_s"]
            print(f"{size:>16} {head:>6}: jit median {j['median_ms']:7.3f} ms, p99 "
                  f"{j['p99_ms']:7.3f} ms, {j['plans_per_s']:8.1f} plans/s (compile "
                  f"{r['compile_s']:.1f} s) | eager median {e['median_ms']:8.2f} ms, "
                  f"{e['plans_per_s']:6.1f} plans/s | jit/eager {ratio:.0f}x | |jit - eager| "
                  f"{r['max_abs_jit_minus_eager']:.1e} | goal <= 2 ms: "
                  f"{'met' if r['meets_goal'] else 'NOT met'}", flush=True)
    head_row = next(r for r in rows if r["size"] == args.sizes[-1])
    print_result(
        "policy_latency",
        head_row["jit"]["plans_per_s"],
        {"eager_flax_apply": head_row["eager"]["plans_per_s"]},
        accuracy={f"{r['size']}/{r['head']}/max_abs_jit_minus_eager": r["max_abs_jit_minus_eager"]
                  for r in rows},
        settings={
            "batch": 1,
            "headline": f"{head_row['size']}/{head_row['head']}",
            "goal_ms": 1e3 * GOAL_S,
            "cases": rows,
            "calls": args.calls,
            "eager_calls": args.eager_calls,
            "warmup": args.warmup,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
        },
    )


if __name__ == "__main__":
    main()
