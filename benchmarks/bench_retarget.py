"""Retargeting throughput: dexjax's batched LM against what a user would pick instead, in one run,
on the same targets, with accuracy side by side.

    python benchmarks/bench_retarget.py --batch 16 64 --baseline-frames 100
    python benchmarks/bench_retarget.py --batch 4096 16384 --frames 621   # on a GPU

Inputs: B copies of the real 621-frame MediaPipe sequence (assets/data), with 1 mm Gaussian
keypoint noise (64 distinct noisy copies, repeated for larger batches), cut to --frames frames,
mapped to per-finger palm-frame targets.

- ours: ``retarget_arrays_split`` (on a CPU the batch split over one thread per core, each chunk
  one call of the jitted ``retarget_arrays_batch``; on a GPU one call; frames/s timed on a second
  call, after compilation).
- scipy_numpy_pool: dexjax.retarget.reference, the same two-stage algorithm written in numpy
  (forward kinematics and analytic Jacobians of each finger from the model constants) with
  ``scipy.optimize.least_squares`` (trf, bounds) per stage at our LM's tolerances (xtol, ftol,
  gtol), one sequence per task over a process pool of ``os.cpu_count()`` workers (started and
  warmed before the clock), on the first --baseline-frames frames of --baseline-sequences
  sequences.
- mink: differential IK on assets/hand.xml (five position-only fingertip FrameTasks, the DIP
  couplings as an equality constraint, configuration limits, the daqp QP solver), warm-started
  along each sequence, up to --mink-iters integration steps per frame (stops at 0.01 mm), over
  the same process pool. Skipped with a note where mink is not installed.

Accuracy: fingertip residuals (distance of each robot fingertip to its target, mm) over the frames
each method solved, median and p95; ours also on the baselines' frames. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from dexjax.data.containers import HandMotion
from dexjax.hand.kinematics import load_hand
from dexjax.hand.model import REAL_SEQUENCE, asset_path, load_hand_mjmodel
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.pipeline import prepare_motion, retarget_arrays_split
from dexjax.retarget.reference import solve_sequence_scipy
from dexjax.spaces import FINGERS, HAND_JOINTS, KEYPOINTS

MINK_TOL = 1e-5  # metres: a mink frame stops once every fingertip is this close


DISTINCT = 64  # noisy sequences made; a larger batch repeats them (a sequence's result does not
# depend on the others in its batch, and the host need not prepare millions of frames)


def make_batch(b: int, t: int, cfg: RetargetConfig, seed: int = 0):
    """B noisy copies of the real sequence -> (keypoints, wrist_pos, wrist_quat, lengths), numpy
    arrays in JAX's default float dtype; copy i is noisy copy ``i % DISTINCT``."""
    kp = np.load(asset_path(REAL_SEQUENCE))[:t]
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, 1e-3, (min(b, DISTINCT), *kp.shape))
    noise[:, :, 0] = 0.0  # the wrist stays the origin
    motions = [HandMotion.from_wrist_frame_keypoints(k, 30.0) for k in kp + noise]
    preps = [prepare_motion(m, cfg) for m in motions]
    dt = jnp.zeros(()).dtype
    rows = np.arange(b) % len(preps)
    return (
        np.stack([p.keypoints for p in preps]).astype(dt)[rows],
        np.zeros((b, t, 3), dt),
        np.tile(np.asarray([1.0, 0, 0, 0], dt), (b, t, 1)),
        np.stack([p.human_lengths for p in preps]).astype(dt)[rows],
    )


def bench_ours(hand, cfg, b, t, workers=None):
    """-> (outputs, compile + first run s, run wall s, run CPU s). ``retarget_arrays_split``:
    the batch split over ``workers`` threads (default one per core), one compiled program."""
    args = make_batch(b, t, cfg)
    fn = functools.partial(retarget_arrays_split, cfg=cfg, workers=workers)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(hand, *args))
    compile_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(hand, *args))
    return out, compile_s, time.perf_counter() - t0, time.process_time() - c0


@functools.cache
def _worker_hand():
    return load_hand()


def _scipy_task(targets: np.ndarray):
    cfg = RetargetConfig()
    tol = (cfg.lm.xtol, cfg.lm.ftol, cfg.lm.gtol)
    return solve_sequence_scipy(_worker_hand(), targets, cfg, tol)


class _MinkHand:
    """mink on the hand model: five position-only fingertip tasks (palm-frame targets)."""

    def __init__(self):
        import mink
        import mujoco

        self.mink, self.model = mink, load_hand_mjmodel()
        self.config = mink.Configuration(self.model)
        data = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, data)
        palm = self.model.body("palm")
        self.palm_pos, self.palm_rot = data.xpos[palm.id].copy(), data.xmat[palm.id].reshape(3, 3)
        self.sites = [f"kp_{f}_tip" for f in FINGERS]
        assert all(f"{f}_tip" in KEYPOINTS for f in FINGERS)
        self.tasks = [
            mink.FrameTask(s, "site", position_cost=1.0, orientation_cost=0.0) for s in self.sites
        ]
        self.limits = [mink.ConfigurationLimit(self.model)]
        eq = [mink.EqualityConstraintTask(self.model, cost=1.0)] if self.model.neq else []
        self.constraints = eq
        self.qadr = [self.model.joint(j).qposadr[0] for j in HAND_JOINTS]

    def tips(self) -> np.ndarray:
        """[F, 3] fingertips in the palm frame, m."""
        world = np.stack([self.config.data.site(s).xpos for s in self.sites])
        return (world - self.palm_pos) @ self.palm_rot

    def solve_sequence(self, tips: np.ndarray, iters: int):
        """tips [T, F, 3] palm-frame targets -> (q [T, 16] rad, residual [T, F] m)."""
        q = np.zeros((tips.shape[0], len(HAND_JOINTS)))
        err = np.zeros(tips.shape[:2])
        for t, target in enumerate(tips):
            world = self.palm_pos + target @ self.palm_rot.T
            for task, x in zip(self.tasks, world):
                task.set_target(self.mink.SE3.from_translation(x))
            for _ in range(iters):
                vel = self.mink.solve_ik(
                    self.config,
                    self.tasks,
                    1.0,
                    "daqp",
                    damping=1e-6,
                    limits=self.limits,
                    constraints=self.constraints,
                )
                self.config.integrate_inplace(vel, 1.0)
                if np.max(np.linalg.norm(self.tips() - target, axis=-1)) < MINK_TOL:
                    break
            q[t] = self.config.q[self.qadr]
            err[t] = np.linalg.norm(self.tips() - target, axis=-1)
        return q, err


def _mink_task(args):
    tips, iters = args
    return _MinkHand().solve_sequence(tips, iters)


def _pool_run(pool, fn, jobs):
    """Run jobs over the warm pool -> (results, wall s)."""
    t0 = time.perf_counter()
    out = list(pool.map(fn, jobs))
    return out, time.perf_counter() - t0


def _accuracy(err: np.ndarray) -> dict:
    return {"median_mm": float(1e3 * np.median(err)), "p95_mm": float(1e3 * np.percentile(err, 95))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, nargs="+", default=[16, 64], help="sequences per call")
    p.add_argument("--frames", type=int, default=621, help="frames per sequence (<= 621)")
    p.add_argument("--baseline-sequences", type=int, default=0, help="default: cpu_count")
    p.add_argument("--baseline-frames", type=int, default=100, help="frames per baseline sequence")
    p.add_argument("--mink-iters", type=int, default=20, help="mink steps per frame at most")
    p.add_argument("--threads", type=int, default=0, help="ours: threads (default cpu_count)")
    args = p.parse_args()
    cfg = RetargetConfig()
    hand = load_hand()
    cores = os.cpu_count()
    threads = cores if jax.default_backend() == "cpu" else 1  # retarget_arrays_split's default
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()}), {cores} CPU cores"
    print(f"device: {device}; dtype {jnp.zeros(()).dtype}", flush=True)
    ours = {}
    for b in args.batch:
        out, compile_s, run_s, cpu_s = bench_ours(hand, cfg, b, args.frames, args.threads or None)
        res = np.asarray(out["fingertip_residual"])
        ours[b] = (b * args.frames / run_s, out)
        print(
            f"ours    batch {b:5d} x {args.frames} frames: compile+run {compile_s:6.1f} s, run "
            f"{run_s:7.3f} s ({cpu_s:.2f} CPU s), {b * args.frames / run_s:10,.0f} frames/s; tip "
            f"residual median {1e3 * np.median(res):.4f} mm, p95 {1e3 * np.percentile(res, 95):.2f}"
            f" mm; converged {100 * np.asarray(out['converged']).mean():.2f}%",
            flush=True,
        )
    best_b = max(ours, key=lambda b: ours[b][0])
    out0 = ours[args.batch[0]][1]
    n_seq = min(args.baseline_sequences or cores, args.batch[0])
    n_fr = min(args.baseline_frames, args.frames)
    targets = np.asarray(out0["targets"][:n_seq, :n_fr], np.float64)  # [S, T, F, C, 3]
    ours_err = np.asarray(out0["fingertip_residual"][:n_seq, :n_fr])
    baselines, notes = {}, {}
    accuracy = {
        "ours": _accuracy(np.asarray(ours[best_b][1]["fingertip_residual"])),
        "ours_on_baseline_frames": _accuracy(ours_err),
    }
    # spawn: forking a process that runs JAX's threads is unsafe
    with ProcessPoolExecutor(cores, mp_context=multiprocessing.get_context("spawn")) as pool:
        _pool_run(pool, _scipy_task, [targets[0, :2]] * cores)  # start and import in every worker
        sp, sp_s = _pool_run(pool, _scipy_task, list(targets))
        baselines["scipy_numpy_pool"] = n_seq * n_fr / sp_s
        accuracy["scipy_numpy_pool"] = _accuracy(np.stack([e for _, e in sp]))
        q_sp = np.stack([q for q, _ in sp])
        q_ours = np.asarray(out0["actions"][:n_seq, :n_fr, :16])
        print(
            f"scipy   numpy least_squares, pool of {cores}, {n_seq} x {n_fr} frames: {sp_s:.2f} s, "
            f"{baselines['scipy_numpy_pool']:,.1f} frames/s; {accuracy['scipy_numpy_pool']}; "
            f"median |q_ours - q_scipy| {np.median(np.abs(q_ours - q_sp)):.1e} rad",
            flush=True,
        )
        try:
            import mink  # noqa: F401
        except ImportError as e:
            notes["mink"] = f"skipped: mink not importable ({e}); pip install mink daqp"
        else:
            jobs = [(tips, args.mink_iters) for tips in targets[:, :, :, -1]]
            _pool_run(pool, _mink_task, [(jobs[0][0][:2], 1)] * cores)
            mk, mk_s = _pool_run(pool, _mink_task, jobs)
            baselines["mink"] = n_seq * n_fr / mk_s
            accuracy["mink"] = _accuracy(np.stack([e for _, e in mk]))
            print(
                f"mink    daqp, pool of {cores}, {n_seq} x {n_fr} frames: {mk_s:.2f} s, "
                f"{baselines['mink']:,.1f} frames/s; {accuracy['mink']}",
                flush=True,
            )
    best = ours[best_b][0]
    for name, rate in baselines.items():
        print(f"ours (batch {best_b}) / {name}: {best / rate:,.0f}x")
    print(
        json.dumps(
            {
                "bench": "retarget",
                "device": device,
                "ours_per_s": best,
                "baselines": baselines,
                "accuracy": accuracy,
                "settings": {
                    "batch": best_b,
                    "frames": args.frames,
                    "ours_per_batch": {str(b): ours[b][0] for b in ours},
                    "baseline_sequences": n_seq,
                    "baseline_frames": n_fr,
                    "scipy_tolerances": [cfg.lm.xtol, cfg.lm.ftol, cfg.lm.gtol],
                    "mink_iters": args.mink_iters,
                    "mink_tol_m": MINK_TOL,
                    "workers": cores,
                    "ours_threads": min(args.threads or threads, best_b),
                    **({"notes": notes} if notes else {}),
                },
            }
        )
    )


if __name__ == "__main__":
    main()
