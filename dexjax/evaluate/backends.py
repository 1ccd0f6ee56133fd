"""Closed-loop evaluation of a trained policy on the pick-and-place task: MJX (one jit, vmapped
over episodes) or C MuJoCo (a Python loop), the same rows either way.

Episode i of an evaluation with seed s uses jax key fold_in(PRNGKey(s), i) on MJX and numpy seed
``c_seed(s, i)`` on C MuJoCo (cube start and observation noise both come from it, so noise is
drawn per episode). The two backends therefore run the same conditions with different draws.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import schema as S
from dexjax.configs import check_positive_ints, to_dict
from dexjax.evaluate.epoch_rows import EpochRows
from dexjax.evaluate.metrics import aggregate, episode_rows
from dexjax.evaluate.rollout import (
    DEFAULT_BLEND,
    check_blend,
    command_steps,
    rollout,
    rollout_python,
)
from dexjax.models.policy import predict_chunk
from dexjax.parallel import make_sharded
from dexjax.progress import progress
from dexjax.results import (
    ResultsDir,
    atomic_open,
    check_output_folder,
    folder_lock,
)
from dexjax.sim.cenv import CEnv
from dexjax.sim.demos import read_index, task_config
from dexjax.sim.task import EnvConfig
from dexjax.spaces import OBJ_POS, chunk_to_world, object_features

BACKENDS = ("mjx", "c")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """One evaluation condition.

    Attributes:
        episodes: K episodes.
        noise: factor on the paper's observation noise (replaces EnvConfig.noise_scale).
        backend: "mjx" (jit + vmap; for GPUs) or "c" (C MuJoCo, one episode at a time; CPUs).
        real_robot: feed the commanded actions back as robot state (the paper's real robot).
        seed: evaluation seed (episode keys / seeds derive from it).
        batch: episodes per compiled MJX call (memory); the last batch is padded.
        num_steps: steps per episode; 0 = EnvConfig.episode_len.
        blend: how a plan's actions meet the previous plan's (dexjax.evaluate.rollout.BLENDS):
            "crossfade" (default) fades from the previous chunk into the new one over the frames
            both predict (dexjax.evaluate.rollout.executed_actions); "none" executes each chunk
            as planned (Algorithm 1 as the paper writes it). Measured on the default
            quickstart's two policies (32 C episodes per condition, seed 0, clean / noisy), none
            -> crossfade: latent final distance 27.9 / 17.0 -> 6.9 / 9.7 cm, lifted 100 / 62 ->
            97 / 94%, success 9 / 0 -> 47 / 22%; direct 7.5 / 11.4 -> 4.5 / 4.8 cm, lifted
            91 / 66 -> 84 / 91%, success 31 / 16 -> 72 / 62%; the mean commanded wrist step at
            plan boundaries 51 -> 2 mm (latent) and 24 / 36 -> 2 mm (direct), inside plans 1-2
            mm either way.
        keep_rollouts: C MuJoCo only: save the first this-many episodes (actions, cube start,
            start action, seed, outcome) as ``<out_dir>/rollouts/<config>_ep<i>.npz`` for the
            rollout viewer (dexjax.analysis.rollouts replays them exactly).
    """

    episodes: int = 64
    noise: float = 1.0
    backend: str = "c"
    real_robot: bool = False
    seed: int = 0
    batch: int = 256
    num_steps: int = 0
    keep_rollouts: int = 0
    blend: str = DEFAULT_BLEND

    def __post_init__(self):
        check_blend(self.blend, "EvalConfig.blend")
        if self.backend not in BACKENDS:
            raise ValueError(f"EvalConfig.backend is {self.backend!r}; expected one of {BACKENDS}")
        check_positive_ints(self, "episodes", "batch")
        for name in ("num_steps", "keep_rollouts"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"EvalConfig.{name} must be an int >= 0, got {v!r}")
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"EvalConfig.noise must be finite and >= 0, got {self.noise!r}")


def make_plan_fn(policy) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
    """plan(buffer [L, A], object_pose [7], pad [L]) -> tau [N, A] in physical units and world
    coordinates, for one episode (vmap it), from a dexjax.train.policy_checkpoint.TrainedPolicy. A chunk in
    the "anchor" frame is turned back into world actions on the sensed state it starts from,
    buffer[anchor_index] (as the training targets were made, dexjax.train.policy_data)."""
    cfg, norm, decode = policy.cfg.policy, policy.norm, policy.decode
    params = policy.params

    def plan(buffer, object_pose, pad):
        tau = predict_chunk(
            cfg,
            params,
            decode,
            norm.states(buffer)[None],
            norm.object_pose(object_features(object_pose, buffer[-1], cfg.object_input))[None],
            pad[None],
        )
        return chunk_to_world(norm.actions_back(tau[0]), buffer[cfg.anchor_index],
                              cfg.chunk_frame)

    return plan


def c_seed(seed: int, episode: int) -> int:
    """The numpy seed of C-MuJoCo episode ``episode`` of an evaluation with ``seed``."""
    return int(seed) * 1_000_003 + int(episode)


def episode_steps(env_cfg, eval_cfg: EvalConfig) -> int:
    """Control steps per episode: eval_cfg.num_steps, or the task's episode_len when 0."""
    return eval_cfg.num_steps or env_cfg.episode_len


def mjx_episode_fn(policy, env_cfg, m, num_steps: int, real_robot: bool, blend: str) -> Callable:
    """episode(arrays, key, noise_scale=None) -> metrics of one closed-loop MJX episode, arrays =
    (params, norm, decoder_params) of a policy shaped like ``policy``; ``noise_scale`` (a scalar
    or [3] per noise component, dexjax.sim.noise) replaces the task's when given. ``blend``
    (dexjax.evaluate.rollout.BLENDS) has no default: every caller passes its EvalConfig's."""
    from dexjax.sim import env as senv

    def episode(arrays, key, noise_scale=None):
        params, norm, decoder_params = arrays
        plan = make_plan_fn(dataclasses.replace(policy, params=params, norm=norm,
                                                decoder_params=decoder_params))
        state = senv.reset(m, env_cfg, key)
        if noise_scale is not None:
            state = state.replace(noise_scale=noise_scale)
        carry, trace = rollout(policy.cfg.policy, plan,
                               lambda s, a: senv.step(m, env_cfg, s, a), senv.observe, state,
                               num_steps, real_robot=real_robot, record=True, blend=blend)
        return {**senv.episode_metrics(env_cfg, carry.env),
                **command_steps(policy.cfg.policy, trace.actions)}

    return episode


def make_mjx_episodes(policy, env_cfg, eval_cfg: EvalConfig, m=None) -> Callable:
    """episodes(policy, keys [B]) -> per-episode metrics dict of [B] numpy arrays; one compiled
    program over the batch, its episodes sharded over every visible device. The policy's params,
    normalisation and decoder params are arguments, so one compiled function serves every
    checkpoint, seed and demo set of the same configs (``policy`` here only fixes the shapes)."""
    from dexjax.sim import env as senv

    env_cfg = dataclasses.replace(env_cfg, noise_scale=float(eval_cfg.noise))
    m = senv.make_mjx_model(env_cfg) if m is None else m
    episode = mjx_episode_fn(policy, env_cfg, m, episode_steps(env_cfg, eval_cfg),
                             eval_cfg.real_robot, eval_cfg.blend)
    # Episodes are spread over every visible device (dexjax.parallel); one device: jit(vmap).
    run = make_sharded(episode, num_shared=1)
    return lambda pol, keys: run(((pol.params, pol.norm, pol.decoder_params),),
                                 (np.asarray(keys),))


_MJX_EPISODES: dict = {}


def cached_mjx_episodes(policy, env_cfg, eval_cfg: EvalConfig) -> Callable:
    """``make_mjx_episodes`` built once per process for each (policy architecture, VAE config,
    task, noise, robot mode, steps): the seeds and heads of a study share compiled programs."""
    key = (policy.cfg.policy, policy.vae_config, env_cfg, float(eval_cfg.noise),
           eval_cfg.real_robot, episode_steps(env_cfg, eval_cfg), eval_cfg.blend)
    if key not in _MJX_EPISODES:
        _MJX_EPISODES[key] = make_mjx_episodes(policy, env_cfg, eval_cfg)
    return _MJX_EPISODES[key]


def evaluate_mjx(
    policy,
    env_cfg,
    eval_cfg: EvalConfig,
    config: str = "policy",
    m=None,
    episodes_fn: Callable | None = None,
    progress_desc: str = "",
    **extra,
) -> list[dict]:
    """K episodes on MJX in batches of eval_cfg.batch; rows of dexjax.evaluate.metrics.

    episodes_fn: a compiled ``make_mjx_episodes`` to reuse (same policy shapes and configs).
    progress_desc: non-empty: progress per batch under this name (dexjax.progress)."""
    fn = episodes_fn or make_mjx_episodes(policy, env_cfg, eval_cfg, m)
    base = jax.random.PRNGKey(eval_cfg.seed)
    ids = np.arange(eval_cfg.episodes)
    out: dict[str, list] = {}
    bar = progress(len(ids), progress_desc, unit="episodes",
                   disable=None if progress_desc else True)
    for lo in range(0, len(ids), eval_cfg.batch):
        chunk = ids[lo : lo + eval_cfg.batch]
        padded = (
            np.concatenate([chunk, np.full(eval_cfg.batch - len(chunk), chunk[-1])])
            if len(ids) > eval_cfg.batch
            else chunk
        )
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(padded))
        res = jax.device_get(fn(policy, keys))
        for k, v in res.items():
            out.setdefault(k, []).append(np.asarray(v)[: len(chunk)])
        bar.update(len(chunk))
    bar.close()
    metrics = {k: np.concatenate(v) for k, v in out.items()}
    return episode_rows(metrics, config, eval_cfg.seed, **extra)


def evaluate_c(
    policy,
    env_cfg,
    eval_cfg: EvalConfig,
    config: str = "policy",
    env=None,
    plan_fn: Callable | None = None,
    rollout_dir: str | Path | None = None,
    progress_desc: str = "",
    **extra,
) -> list[dict]:
    """K episodes on C MuJoCo (dexjax.sim.cenv.CEnv), one after the other; same rows as MJX.
    The first ``eval_cfg.keep_rollouts`` episodes are saved under ``rollout_dir`` (if given).
    ``progress_desc`` non-empty: progress per episode under this name (dexjax.progress)."""
    env_cfg = dataclasses.replace(env_cfg, noise_scale=float(eval_cfg.noise))
    if env is None:
        env = CEnv(env_cfg)
    else:  # a reused env (its model is built once): only the noise scale changes
        env.cfg = dataclasses.replace(env.cfg, noise_scale=float(eval_cfg.noise))
    plan = plan_fn or jax.jit(make_plan_fn(policy))
    steps = episode_steps(env_cfg, eval_cfg)
    mets = []
    bar = progress(eval_cfg.episodes, progress_desc, unit="episodes",
                   disable=None if progress_desc else True)
    for i in range(eval_cfg.episodes):
        env.reset(c_seed(eval_cfg.seed, i))
        cube_start = np.asarray(env.measure()[1][OBJ_POS])
        start = np.asarray(env.measure()[0])
        trace = rollout_python(policy.cfg.policy, plan, env, steps, real_robot=eval_cfg.real_robot,
                               blend=eval_cfg.blend)
        steps_mm = command_steps(policy.cfg.policy, trace["actions"])
        mets.append({**env.metrics(), **{k: float(v) for k, v in steps_mm.items()}})
        if rollout_dir is not None and i < eval_cfg.keep_rollouts:
            save_rollout(Path(rollout_dir) / f"{config}_ep{i}.npz", trace["actions"], cube_start,
                         start, c_seed(eval_cfg.seed, i), mets[-1], config, eval_cfg.noise, i)
        bar.update()
    bar.close()
    metrics = {k: np.asarray([m[k] for m in mets]) for k in mets[0]}
    return episode_rows(metrics, config, eval_cfg.seed, **extra)


def save_rollout(path: Path, actions: np.ndarray, cube_pos: np.ndarray, start: np.ndarray,
                 seed: int, metrics: dict, policy: str, noise: float, episode: int) -> Path:
    """One C-MuJoCo episode as the rollout viewer reads it (dexjax.analysis.rollouts), written
    atomically (dexjax.results.atomic_open)."""
    with atomic_open(path, "wb") as fh:
        np.savez(fh, actions=np.asarray(actions, np.float32), cube_pos=cube_pos, start=start,
                 **{S.SEED: seed, S.SUCCESS: bool(metrics[S.SUCCESS]),
                    S.ROLLOUT_FINAL_DIST: float(metrics[S.FINAL_DIST]), S.ROLLOUT_POLICY: policy,
                    S.ROLLOUT_NOISE: noise, S.EPISODE: episode, S.FPS: 30.0})
    return path


def evaluate_policy(
    policy, env_cfg, eval_cfg: EvalConfig, config: str = "policy", rollout_dir=None,
    progress_desc: str = "", **extra
) -> list[dict]:
    """Dispatch on eval_cfg.backend; rows carry noise, backend, real_robot and head columns
    (the head: the policy's, unless ``extra`` gives one)."""
    extra = {
        S.NOISE: eval_cfg.noise,
        S.BACKEND: eval_cfg.backend,
        S.REAL_ROBOT: eval_cfg.real_robot,
        S.HEAD: policy.cfg.policy.head,
        **extra,
    }
    if eval_cfg.backend == "mjx":
        return evaluate_mjx(policy, env_cfg, eval_cfg, config, progress_desc=progress_desc,
                            **extra)
    return evaluate_c(policy, env_cfg, eval_cfg, config, rollout_dir=rollout_dir,
                      progress_desc=progress_desc, **extra)


def run_evaluation(policy, env_cfg, eval_cfg: EvalConfig, out_dir: str | Path | None = None,
                   config: str = "policy", **extra) -> tuple[list[dict], list[dict]]:
    """Evaluate and (optionally) write a results folder: config.json, tables/episodes.csv,
    tables/aggregate.csv, summary.json (seconds, episodes per second). Progress goes to stderr
    (dexjax.progress: a bar on a terminal, lines in a log).

    Returns:
        (episode rows, aggregate rows).

    Raises:
        ValueError: ``out_dir`` holds another kind of run (a policy's, a quickstart's:
            dexjax.results.check_output_folder), before any episode runs.
        dexjax.results.FolderBusy: another process writes ``out_dir``.
    """
    if out_dir is not None:
        check_output_folder(out_dir, "evaluate")
    with contextlib.nullcontext() if out_dir is None else folder_lock(out_dir):
        t0 = time.perf_counter()
        rollout_dir = None if out_dir is None else Path(out_dir) / "rollouts"
        if rollout_dir is not None:  # an earlier evaluation's: its record, then its episodes
            (Path(out_dir) / "config.json").unlink(missing_ok=True)
            shutil.rmtree(rollout_dir, ignore_errors=True)
        rows = evaluate_policy(policy, env_cfg, eval_cfg, config, rollout_dir=rollout_dir,
                               progress_desc=f"evaluate {config} (noise {eval_cfg.noise:g})",
                               **extra)
        seconds = time.perf_counter() - t0
        agg = aggregate(rows, by=(S.CONFIG, S.HEAD, S.NOISE, S.BACKEND, S.REAL_ROBOT))
        if out_dir is not None:
            rd = ResultsDir(out_dir)
            rd.write_config({"eval": to_dict(eval_cfg), "env": to_dict(env_cfg),
                             "policy": to_dict(policy.cfg)}, study="evaluate")
            rd.write_table(S.EPISODES_TABLE.name, rows)
            rd.write_table(S.AGGREGATE_TABLE.name, agg)
            rd.write_summary({"seconds": seconds, "episodes_per_second": len(rows) / seconds,
                              "device": str(jax.devices()[0])})
    return rows, agg


def env_config_for(demos_dir: str | Path | None, base: Any = None):
    """The task's EnvConfig: that of a demos folder (goal = mean final object position, start =
    mean start action; dexjax.sim.demos.task_config) when given, else ``base`` (default
    EnvConfig())."""
    if demos_dir is None:
        return EnvConfig() if base is None else base
    return task_config(read_index(demos_dir))


def params_plan_fn(policy) -> Callable:
    """jit(plan(params, buffer [L, A], object_pose [7], pad [L]) -> tau [N, A]): ``make_plan_fn``
    with the policy's params an argument (its normalisation and decoder fixed), so one compiled
    plan serves every epoch and seed of a training run on C MuJoCo."""
    return jax.jit(lambda params, b, o, p: make_plan_fn(
        dataclasses.replace(policy, params=params))(b, o, p))


class EpochEvaluator:
    """An ``eval_fn`` for dexjax.train.policy_loop.fit (epoch curves): evaluates every condition on
    each call and keeps every episode row (with an ``epoch`` column) in ``self.rows``.

    MJX conditions compile once per process (``cached_mjx_episodes``); C-MuJoCo conditions keep
    one environment each. With ``rows_path`` (a .jsonl file) the rows are written after every
    call, atomically, and read back on construction (``EpochRows``), so a training run resumed
    from its checkpoint keeps the evaluations of the epochs before it (a re-evaluated epoch
    replaces its old rows). dexjax.evaluate.study.StudyEvaluator is its form for several seeds
    trained together.

    Args:
        env_cfg: the task.
        conditions: name -> EvalConfig (e.g. {"clean": EvalConfig(noise=0.0), "noisy": ...}).
        rows_path: where the rows live between runs (None: memory only).
        extra: constant columns of every row (e.g. {S.HEAD: "latent", S.NUM_DEMOS: 15}).

    Returns (per call): {"<name>/<column>"} for the columns of
    dexjax.schema.POLICY_EVALS_TABLE.per_condition (final_dist_m, success_rate, nan_episodes).
    """

    def __init__(self, env_cfg, conditions: dict, rows_path: Path | None = None, **extra):
        self.env_cfg = env_cfg
        self.conditions = dict(conditions)
        self.extra = extra
        self.log = EpochRows(rows_path)
        self._envs: dict[str, Any] = {}
        self._plan: Callable | None = None

    @property
    def rows(self) -> list[dict]:
        return self.log.rows

    def evaluated_epochs(self) -> set[int]:
        """Epochs whose rows are complete for every condition."""
        return self.log.evaluated_epochs(self.conditions)

    def __call__(self, policy, epoch: int) -> dict:
        out = {}
        for name, ev in self.conditions.items():
            extra = {S.EPOCH: epoch, S.NOISE: ev.noise, S.BACKEND: ev.backend, **self.extra}
            if ev.backend == "mjx":
                rows = evaluate_mjx(policy, self.env_cfg, ev, name,
                                    episodes_fn=cached_mjx_episodes(policy, self.env_cfg, ev),
                                    **extra)
            else:
                if name not in self._envs:
                    self._envs[name] = CEnv(
                        dataclasses.replace(self.env_cfg, noise_scale=float(ev.noise))
                    )
                self._plan = self._plan or params_plan_fn(policy)
                rows = evaluate_c(policy, self.env_cfg, ev, name, env=self._envs[name],
                                  plan_fn=lambda b, o, p, w=policy.params: self._plan(w, b, o, p),
                                  **extra)
            out.update(self.log.record(epoch, name, rows))
        self.log.save()
        return out
