"""Closed-loop evaluation of several seeds of one head trained together (a study): every seed at
every noise level in one compiled MJX program, or the same rows from C MuJoCo.

Shape letters: S seeds (the leading axis of a stacked policy's params), C noise levels, K episodes
per (seed, noise level), B items per compiled call (an item is one (noise level, episode) pair,
run for all S seeds).

Episode i of seed s uses the key fold_in(PRNGKey(s), i) at every noise level (C MuJoCo: numpy
seed ``c_seed(s, i)``), as ``evaluate_mjx`` / ``evaluate_c`` with EvalConfig(seed=s) do: the rows
of a (seed, noise level) are those evaluations' rows, and the two noise levels, and two heads
evaluated with the same seeds, pair episode by episode (same cube start, same noise draws).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import schema as S
from dexjax.evaluate.backends import (
    EvalConfig,
    episode_steps,
    evaluate_c,
    mjx_episode_fn,
    params_plan_fn,
)
from dexjax.evaluate.epoch_rows import EpochRows
from dexjax.evaluate.metrics import episode_rows
from dexjax.parallel import make_sharded
from dexjax.sim.cenv import CEnv


def condition_name(noise: float) -> str:
    """The condition (``config`` column) of a study's evaluation at ``noise``: "noise<n:g>"."""
    return f"noise{float(noise):g}"


def num_seeds(policy) -> int:
    """S: the leading axis shared by every leaf of ``policy.params`` (a stacked policy)."""
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree.leaves(policy.params)}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"policy.params leading axes are {sorted(map(str, sizes))}; expected one "
                         "seed axis [S, ...] on every leaf (jax.tree.map(jnp.stack, ...))")
    return sizes.pop()


def seed_policy(policy, index: int):
    """Seed ``index`` of a stacked policy: its params [S, ...] sliced, norm and decoder shared."""
    return dataclasses.replace(policy, params=jax.tree.map(lambda x: x[index], policy.params))


def _study_env(env_cfg):
    """The task with its noise scale fixed (each episode's noise level replaces it)."""
    return dataclasses.replace(env_cfg, noise_scale=0.0)


def make_study_episodes(policy, env_cfg, eval_cfg: EvalConfig, m=None) -> Callable:
    """episodes(policy, noise [B], keys [B, S, 2]) -> per-episode metrics dict of [B, S] numpy
    arrays: item b runs every seed s of the stacked ``policy`` (params [S, ...], normalisation and
    decoder params shared) from key keys[b, s] at observation-noise factor noise[b]. One compiled
    program (jit of a vmap over items of a vmap over seeds), its items sharded over every visible
    device (dexjax.parallel); params, noise and keys are arguments, so it serves every epoch,
    noise level and seed count of the same configs (a new B or S compiles again).
    ``eval_cfg.noise`` and ``env_cfg.noise_scale`` are not used."""
    from dexjax.sim import env as senv

    env_cfg = _study_env(env_cfg)
    m = senv.make_mjx_model(env_cfg) if m is None else m
    episode = mjx_episode_fn(policy, env_cfg, m, episode_steps(env_cfg, eval_cfg),
                             eval_cfg.real_robot, eval_cfg.blend)

    def item(arrays, noise, keys):
        params, norm, decoder_params = arrays
        return jax.vmap(lambda p, k: episode((p, norm, decoder_params), k, noise))(params, keys)

    run = make_sharded(item, num_shared=1)
    return lambda pol, noise, keys: run(((pol.params, pol.norm, pol.decoder_params),),
                                        (np.asarray(noise, np.float32), np.asarray(keys)))


_STUDY_EPISODES: dict = {}


def cached_study_episodes(policy, env_cfg, eval_cfg: EvalConfig) -> Callable:
    """``make_study_episodes`` built once per process for each (policy architecture, VAE config,
    task, robot mode, steps, blend): noise is an argument, not part of the key."""
    key = (policy.cfg.policy, policy.vae_config, _study_env(env_cfg), eval_cfg.real_robot,
           episode_steps(env_cfg, eval_cfg), eval_cfg.blend)
    if key not in _STUDY_EPISODES:
        _STUDY_EPISODES[key] = make_study_episodes(policy, env_cfg, eval_cfg)
    return _STUDY_EPISODES[key]


def study_keys(seeds: Sequence[int], episodes: int) -> np.ndarray:
    """[K, S, 2] uint32: episode i of seed s is fold_in(PRNGKey(seeds[s]), i) (evaluate_mjx's)."""
    ids = jnp.arange(episodes)
    keys = jax.vmap(lambda s: jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(s), i))(
        ids))(jnp.asarray(seeds))
    return np.asarray(keys).swapaxes(0, 1)


def study_mjx_metrics(policy, seeds: Sequence[int], noise_levels: Sequence[float],
                      eval_cfg: EvalConfig, episodes_fn: Callable) -> dict[str, np.ndarray]:
    """Per-episode metrics [C, K, S] of every (noise level, episode, seed), from ``episodes_fn``
    (a ``make_study_episodes``) in calls of max(1, eval_cfg.batch // S) items (each all S seeds;
    the last call padded with its last item when there are several calls)."""
    k, c = eval_cfg.episodes, len(noise_levels)
    keys = study_keys(seeds, k)
    noise = np.repeat(np.asarray(noise_levels, np.float32), k)  # item j = (j // K, j % K)
    items = np.arange(c * k)
    per_call = max(1, eval_cfg.batch // len(seeds))
    out: dict[str, list] = {}
    for lo in range(0, len(items), per_call):
        chunk = items[lo : lo + per_call]
        if len(items) > per_call:
            chunk = np.concatenate([chunk, np.full(per_call - len(chunk), chunk[-1])])
        res = episodes_fn(policy, noise[chunk], keys[chunk % k])
        n = min(per_call, len(items) - lo)
        for name, v in res.items():
            out.setdefault(name, []).append(np.asarray(v)[:n])
    return {name: np.concatenate(v).reshape(c, k, len(seeds)) for name, v in out.items()}


def evaluate_study(policy, seeds: Sequence[int], env_cfg, eval_cfg: EvalConfig,
                   noise_levels: Sequence[float], *, episodes_fn: Callable | None = None,
                   envs: dict | None = None, plan_fn: Callable | None = None,
                   **extra) -> list[list[dict]]:
    """eval_cfg.episodes episodes of every seed at every noise level -> one list of rows per seed
    (noise levels in order; condition ``condition_name(noise)``), each row as
    ``evaluate_policy`` makes it for that seed's policy with EvalConfig(noise=n, seed=seeds[s]):
    columns noise, backend, real_robot, head (the policy's unless ``extra`` gives one),
    train_seed = seeds[s], then ``extra``.

    Args:
        policy: a TrainedPolicy whose params carry a leading seed axis [S, ...].
        seeds: [S] the training seeds; also each seed's evaluation seed.
        noise_levels: [C] factors on the paper's observation noise.
        episodes_fn: MJX: a compiled ``make_study_episodes`` to reuse (default: the cached one).
        envs: C MuJoCo: noise level -> CEnv, filled as used (pass one dict to reuse them).
        plan_fn: C MuJoCo: a ``params_plan_fn`` of this policy to reuse.
    """
    if num_seeds(policy) != len(seeds):
        raise ValueError(f"policy.params hold {num_seeds(policy)} seeds, {len(seeds)} seeds given")
    names = [condition_name(n) for n in noise_levels]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"noise_levels are {list(noise_levels)}; expected at least one, all "
                         "distinct")
    cols = {S.BACKEND: eval_cfg.backend, S.REAL_ROBOT: eval_cfg.real_robot,
            S.HEAD: policy.cfg.policy.head}
    labels = [[{S.NOISE: float(n), **cols, S.TRAIN_SEED: int(seed), **extra}
               for n in noise_levels] for seed in seeds]  # [S][C] row columns
    if eval_cfg.backend == "mjx":
        metrics = study_mjx_metrics(policy, seeds, noise_levels, eval_cfg,
                                    episodes_fn or cached_study_episodes(policy, env_cfg, eval_cfg))
        return [[r for c, name in enumerate(names)
                 for r in episode_rows({k: v[c, :, s] for k, v in metrics.items()}, name, seed,
                                       **labels[s][c])]
                for s, seed in enumerate(seeds)]
    envs = {} if envs is None else envs
    plan = plan_fn or params_plan_fn(policy)
    out = []
    for s, seed in enumerate(seeds):
        pol = seed_policy(policy, s)
        rows = []
        for c, (noise, name) in enumerate(zip(noise_levels, names)):
            if float(noise) not in envs:
                envs[float(noise)] = CEnv(dataclasses.replace(env_cfg, noise_scale=float(noise)))
            ev = dataclasses.replace(eval_cfg, noise=float(noise), seed=int(seed))
            rows += evaluate_c(pol, env_cfg, ev, name, env=envs[float(noise)],
                               plan_fn=lambda b, o, p, w=pol.params: plan(w, b, o, p),
                               **labels[s][c])
        out.append(rows)
    return out


class StudyEvaluator:
    """The evaluation hook of seeds trained together (dexjax.train.policy_loop.fit_seeds'
    ``eval_stacked``): ``evaluator(policy, epoch)`` with one TrainedPolicy whose params carry a
    leading seed axis [S, ...] evaluates every seed at every noise level (``evaluate_study``: one
    compiled MJX program for all, compiled once per process) and returns, per seed, {"<condition>
    /<column>"} for the columns of dexjax.schema.POLICY_EVALS_TABLE.per_condition (condition
    ``condition_name(noise)``), as ``EpochEvaluator`` does for one seed.

    Seed i's rows (with ``epoch``, ``columns(epoch)`` and ``extra``) are kept in
    ``self.logs[i]`` (dexjax.evaluate.epoch_rows.EpochRows) and written to ``rows_paths[i]`` (a
    .jsonl file) after every call, atomically; they are read back on construction, so a resumed
    study keeps its earlier epochs. An epoch whose rows are already complete for every seed is
    not evaluated again: a run retrained from its start (cut before a checkpoint came back)
    repeats the same seeded run (dexjax.train.policy_loop: fit == make_train), so the closed
    loop of those epochs was measured already; its recorded rows give the call's summaries.

    Args:
        env_cfg: the task.
        eval_cfg: episodes, backend, batch (episodes per compiled call), steps, blend, robot mode;
            its noise and seed are not used (noise_levels and each seed stand in for them).
        noise_levels: [C] observation-noise factors.
        seeds: [S] training seeds, in the order of the params' seed axis.
        rows_paths: [S] one .jsonl path per seed (None: memory only).
        columns: epoch -> columns added to that epoch's rows (e.g. steps, samples, epoch_unit).
        log: a line per evaluation with its episodes per second (None = quiet).
        extra: constant columns of every row (e.g. {S.HEAD: "latent", S.NUM_DEMOS: 15}).
    """

    def __init__(self, env_cfg, eval_cfg: EvalConfig, noise_levels: Sequence[float],
                 seeds: Sequence[int], rows_paths: Sequence[Path | None],
                 columns: Callable[[int], dict] = lambda epoch: {},
                 log: Callable[[str], None] | None = None, **extra):
        if len(rows_paths) != len(seeds):
            raise ValueError(f"{len(rows_paths)} rows paths for {len(seeds)} seeds; expected one "
                             "each")
        self.env_cfg, self.eval_cfg = env_cfg, eval_cfg
        self.noise_levels = [float(n) for n in noise_levels]
        self.seeds = [int(s) for s in seeds]
        self.columns, self.extra, self.log = columns, extra, log
        self.logs = [EpochRows(p) for p in rows_paths]
        self._envs: dict = {}
        self._plan: Callable | None = None

    @property
    def conditions(self) -> list[str]:
        return [condition_name(n) for n in self.noise_levels]

    def evaluated_epochs(self, seed_index: int) -> set[int]:
        """Epochs whose rows are complete for every noise level of seed ``seeds[seed_index]``."""
        return self.logs[seed_index].evaluated_epochs(self.conditions)

    def __call__(self, policy, epoch: int) -> list[dict]:
        if self.eval_cfg.backend == "c":
            self._plan = self._plan or params_plan_fn(policy)
        if all(epoch in self.evaluated_epochs(i) for i in range(len(self.seeds))):
            if self.log:
                self.log(f"epoch {epoch}: evaluated already (its rows kept)")
            return [{k: v for name in self.conditions for k, v in log.summary(epoch, name).items()}
                    for log in self.logs]
        t0 = time.perf_counter()
        per_seed = evaluate_study(policy, self.seeds, self.env_cfg, self.eval_cfg,
                                  self.noise_levels, envs=self._envs, plan_fn=self._plan,
                                  **{S.EPOCH: epoch, **self.columns(epoch), **self.extra})
        if self.log:
            n, dt = sum(len(rows) for rows in per_seed), time.perf_counter() - t0
            self.log(f"epoch {epoch}: evaluated {n} episodes ({self.eval_cfg.backend}) in "
                     f"{dt:.1f} s, {n / dt:.1f} episodes/s")
        out = []
        for log, rows in zip(self.logs, per_seed):
            summary = {}
            for name in self.conditions:
                summary.update(log.record(epoch, name, [r for r in rows if r[S.CONFIG] == name]))
            log.save()
            out.append(summary)
        return out
