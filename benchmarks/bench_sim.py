"""Physics steps per second of the pick-and-place task: MJX (jit + vmap over a batch of worlds,
the rollout a lax.scan) over a sweep of batch sizes, against C MuJoCo in one process and on a
process pool over every CPU core of the same machine, in the same run.

Every backend replays the same open-loop actions: the scripted hook grasp of each world's cube
from frame 40 (the end of the reach: the fingers then enter the handle, close and lift, so the
counts include finger-handle and cube-table contacts). One control step (1/30 s) is
EnvConfig.substeps physics steps; rates are in physics steps/s (worlds x physics steps / s).
Accuracy: the final cube positions of the first worlds of the largest MJX batch against C
MuJoCo replaying the same actions. ``--physics`` (e.g. "iterations=2,ls_iterations=4", the
settings benchmarks/mjx_settings.py keeps) sets EnvConfig's physics fields for every backend alike.

The MJX programs of all batch sizes are compiled concurrently, one thread each (XLA compiles
outside the GIL), each as soon as it is traced, then timed one after the other (best of
--repeats).

    python benchmarks/bench_sim.py                                        # CPU: small batches
    python benchmarks/bench_sim.py --steps 60 --c-steps 240               # GPU: 1 .. 8192
Ends with one JSON line (benchmarks/common.py).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import physics_config, print_result


def compile_parallel(lowered: Iterable) -> list[tuple[object, float]]:
    """Compile jax ``Lowered`` programs concurrently, one thread each (at most os.cpu_count()).

    ``lowered`` may be a generator: each program is handed to a thread as soon as it is
    yielded, so tracing the next one (Python, in this thread) overlaps the compiles already
    running.

    Returns:
        [(compiled program, compile s)] in the order given (each time measured in its own
        thread, so it includes waiting for the cores the others use).
    """
    def one(lo):
        t0 = time.perf_counter()
        c = lo.compile()
        return c, time.perf_counter() - t0

    with ThreadPoolExecutor(max(1, os.cpu_count() or 1)) as pool:
        futures = [pool.submit(one, lo) for lo in lowered]
        return [f.result() for f in futures]


def _grasp_actions(cubes: np.ndarray, steps: int) -> np.ndarray:
    """[B, steps, 25] the scripted grasp of each cube start [B, 3], from frame 40 (the end of
    the reach: the fingers then enter the handle, close and lift, so contacts are counted)."""
    import jax
    import jax.numpy as jnp

    from dexjax.sim.scripted import scripted_grasp

    a = np.asarray(jax.vmap(scripted_grasp)(jnp.asarray(cubes, jnp.float32)))
    if steps > a.shape[1] - 40:
        a = np.concatenate([a, np.repeat(a[:, -1:], steps - a.shape[1] + 40, axis=1)], axis=1)
    return a[:, 40:40 + steps]


def _cubes(n: int, seed: int = 0) -> np.ndarray:
    """[n, 3] m, cube starts uniform in the task's start region at the resting height."""
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.task import EnvConfig

    env = CEnv(EnvConfig())
    lo, hi = env.start_region
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(lo, hi, (n, 2)), np.full((n, 1), env.cube_rest[2])], 1)


def bench_mjx(cfg, batches: list[int], steps: int, repeats: int) -> tuple[dict, np.ndarray,
                                                                           tuple]:
    """MJX rollouts of ``steps`` control steps at each batch size, physics settings ``cfg``
    (EnvConfig).

    Returns:
        ({batch: (physics steps/s, compile s)}, final cube positions [B_max, 3] of the largest
        batch, (cubes [B_max, 3], actions [B_max, steps, 25]) it replayed).
    """
    import jax
    import jax.numpy as jnp

    from dexjax.sim import env as E

    m = E.make_mjx_model(cfg)
    top = max(batches)
    cubes = _cubes(top)
    acts_np = _grasp_actions(cubes, steps)
    acts = jnp.asarray(acts_np)
    keys = jax.random.split(jax.random.PRNGKey(0), top)
    reset = jax.jit(jax.vmap(lambda m, k, c, a: E.reset(m, cfg, k, cube_pos=c, start=a),
                             in_axes=(None, 0, 0, 0)))
    s_all = reset(m, keys, jnp.asarray(cubes, jnp.float32), acts[:, 0])

    def roll(m, s, a):
        s, _ = E.rollout(m, cfg, s, a)
        return s.data.qpos[s.ids.cube_qadr:s.ids.cube_qadr + 3]

    roll = jax.jit(jax.vmap(roll, in_axes=(None, 0, 0)))
    args = {b: (m, jax.tree.map(lambda x, b=b: x[:b], s_all), acts[:b]) for b in batches}
    compiled = dict(zip(batches, compile_parallel(roll.lower(*args[b]) for b in batches)))
    out, final = {}, None
    for b in batches:
        fn, compile_s = compiled[b]
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = jax.block_until_ready(fn(*args[b]))
            best = min(best, time.perf_counter() - t0)
        out[b] = (b * steps * cfg.substeps / best, compile_s)
        if b == top:
            final = np.asarray(res)
    return out, final, (cubes, acts_np)


def _c_worker(args) -> tuple[int, np.ndarray]:
    """Replay episodes (EnvConfig, cubes [n, 3], actions [n, T, 25]) on C MuJoCo from each first
    action.

    Returns:
        (physics steps done, final cube positions [n, 3])."""
    cfg, cubes, acts = args
    from dexjax.sim.cenv import CEnv

    env = CEnv(cfg)
    n, final = 0, []
    for c, a in zip(cubes, acts):
        env.replay(a, cube_pos=c, start=a[0])
        final.append(env.measure()[1][:3])
        n += len(a) * env.cfg.substeps
    return n, np.asarray(final).reshape(-1, 3)


def bench_c(cfg, episodes: int, steps: int) -> float:
    """Physics steps/s of one C MuJoCo process (this one), physics settings ``cfg``."""
    cubes = _cubes(episodes)
    acts = _grasp_actions(cubes, steps).astype(np.float64)
    t0 = time.perf_counter()
    n, _ = _c_worker((cfg, cubes, acts))
    return n / (time.perf_counter() - t0)


def bench_c_pool(cfg, episodes_per_worker: int, steps: int, workers: int) -> float:
    """Physics steps/s of ``workers`` C MuJoCo processes (spawned), each replaying its own
    episodes; process start and imports are done by a warm-up map before the clock starts."""
    cubes = _cubes(episodes_per_worker * workers)
    acts = _grasp_actions(cubes, steps).astype(np.float64)
    chunks = [(cfg, cubes[i::workers], acts[i::workers]) for i in range(workers)]
    # The workers run C MuJoCo only: keep their JAX (imported with dexjax) off the GPU, which the
    # parent holds.
    saved = os.environ.get("JAX_PLATFORMS")
    os.environ["JAX_PLATFORMS"] = "cpu"
    try:
        with mp.get_context("spawn").Pool(workers) as pool:
            pool.map(_c_worker, [(cfg, c[:1], a[:1, :2]) for _, c, a in chunks])  # warm-up
            t0 = time.perf_counter()
            n = sum(k for k, _ in pool.map(_c_worker, chunks))
            return n / (time.perf_counter() - t0)
    finally:
        if saved is None:
            os.environ.pop("JAX_PLATFORMS")
        else:
            os.environ["JAX_PLATFORMS"] = saved


def main(argv=None) -> None:
    import jax

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    on_gpu = jax.default_backend() == "gpu"
    p.add_argument("--batch-sizes", type=int, nargs="+",
                   default=[1, 8, 64, 512, 1024, 2048, 4096, 8192] if on_gpu else [1, 4, 16])
    p.add_argument("--steps", type=int, default=30, help="control steps per MJX rollout")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--c-episodes", type=int, default=8, help="episodes per C process")
    p.add_argument("--c-steps", type=int, default=150, help="control steps per C episode")
    p.add_argument("--workers", type=int, default=os.cpu_count(), help="C pool processes")
    p.add_argument("--check-worlds", type=int, default=4,
                   help="worlds of the largest MJX batch replayed in C MuJoCo for accuracy")
    p.add_argument("--physics", default="default",
                   help="EnvConfig physics settings for every backend, e.g. iterations=2")
    args = p.parse_args(argv)
    if min(args.batch_sizes) < 1 or args.steps < 1 or args.workers < 1:
        raise ValueError(f"batch sizes {args.batch_sizes}, steps {args.steps}, workers "
                         f"{args.workers}; expected each >= 1")

    cfg = physics_config(args.physics)
    sub = cfg.substeps
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind}; CPU cores: {os.cpu_count()}; "
          f"jax {jax.__version__}; {sub} physics steps per control step; physics "
          f"{args.physics}", flush=True)
    c1 = bench_c(cfg, args.c_episodes, args.c_steps)
    cp = bench_c_pool(cfg, args.c_episodes, args.c_steps, args.workers)
    t0 = time.perf_counter()
    mjx, final, (cubes, acts) = bench_mjx(cfg, sorted(set(args.batch_sizes)), args.steps,
                                          args.repeats)
    mjx_s = time.perf_counter() - t0
    k = min(args.check_worlds, len(final))
    _, final_c = _c_worker((cfg, cubes[:k], acts[:k].astype(np.float64)))
    err_mm = 1e3 * np.linalg.norm(final[:k] - final_c, axis=1)

    rows = [("C MuJoCo, 1 process", 1, c1, ""),
            (f"C MuJoCo, pool of {args.workers}", args.workers, cp, "")]
    rows += [(f"MJX batch {b}", b, r, f"{c:.0f}") for b, (r, c) in mjx.items()]
    print(f"{'backend':28s} {'worlds':>7s} {'physics/s':>12s} {'x C pool':>9s} {'compile s':>9s}")
    for name, b, r, comp in rows:
        print(f"{name:28s} {b:7d} {r:12,.0f} {r / cp:9.2f} {comp:>9s}")
    print(f"MJX: all batch sizes compiled in parallel and timed in {mjx_s:.0f} s; final cube of "
          f"{k} worlds vs C MuJoCo: max {err_mm.max():.2f} mm")
    best_b = max(mjx, key=lambda b: mjx[b][0])
    print_result(
        "sim",
        mjx[best_b][0],
        {f"c_pool_{args.workers}": cp, "c_1_process": c1},
        accuracy={"mjx_vs_c_final_cube_mm_max": float(err_mm.max()), "worlds_checked": k,
                  "note": f"the largest batch after {args.steps} control steps of the grasp"},
        settings={"unit": "physics steps/s", "batch": best_b, "substeps": sub,
                  "physics": args.physics,
                  "mjx_steps": args.steps, "repeats": args.repeats,
                  "mjx_per_batch": {b: r for b, (r, _) in mjx.items()},
                  "mjx_compile_s": {b: c for b, (_, c) in mjx.items()},
                  "mjx_over_pool": mjx[best_b][0] / cp, "c_workers": args.workers,
                  "c_episodes_per_worker": args.c_episodes, "c_steps": args.c_steps},
    )


if __name__ == "__main__":
    main()
