"""Robustness curves: one trained policy evaluated at many observation-noise levels at once.

A level is (component, scale): noise of ``scale`` x the paper's sigmas (dexjax.sim.noise) on the
joint angles, positions or orientations alone, or on all of them (component ``"all"``). Scale 0 is
one clean level (``("all", 0.0)``) shared by every component's curve: no noise on a component is
no noise at all.

Episode i of every level uses the same episode key / seed as episode i of ``evaluate_mjx`` /
``evaluate_c`` with the same ``EvalConfig.seed`` (dexjax.evaluate.backends): the levels differ in
the noise factor only, not in the cube starts or the standard-normal draws (common random
numbers), so a batched evaluation over levels gives the rows that per-level evaluations give.

On MJX every episode of every level is one vmapped batch, B = levels x episodes, with the noise
factors a per-episode array [B, 3] (``EnvState.noise_scale`` is traced); on C MuJoCo the levels
run one after the other in a loop over one environment.

Breaking (``break_scale``): the smallest scale > 0 whose success-rate 95% CI upper bound falls
below half the clean success rate, for a policy whose clean success is distinguishable from none
(its CI lower bound above 0; ``BREAK_RULE``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import schema as S
from dexjax.evaluate.backends import EvalConfig, evaluate_c, make_plan_fn, mjx_episode_fn
from dexjax.evaluate.metrics import episode_rows
from dexjax.parallel import make_sharded
from dexjax.sim import noise
from dexjax.sim.cenv import CEnv

CURVE_COMPONENTS = ("all", *noise.COMPONENTS)
"""The curves of a study: all components together, then each alone."""
SCALES = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0)
"""Noise scales of the study, x the paper's sigmas."""
BREAK_RULE = ("breaks at the smallest noise scale > 0 whose success-rate 95% CI upper bound is "
              "below half the clean (scale 0) success rate; a policy whose clean success-rate "
              "CI lower bound is 0 (its clean success not distinguishable from none) cannot "
              "break by this rule")


def curve_levels(scales: Sequence[float] = SCALES,
                 components: Sequence[str] = CURVE_COMPONENTS) -> list[tuple[str, float]]:
    """The levels (component, scale) to evaluate: the clean level ("all", 0.0) once if 0 is
    among ``scales``, then each component at each scale > 0 (components outer, scales inner, in
    the order given). ValueError naming a bad scale or component, or repeated ones."""
    for s in scales:
        if not (isinstance(s, (int, float)) and math.isfinite(s) and s >= 0):
            raise ValueError(f"noise scale {s!r}; expected finite numbers >= 0")
    for c in components:
        if c not in CURVE_COMPONENTS:
            raise ValueError(f"noise component {c!r}; expected some of {CURVE_COMPONENTS}")
    for name, vals in (("scales", list(scales)), ("components", list(components))):
        if len(set(vals)) != len(vals) or not vals:
            raise ValueError(f"noise {name} {vals}: expected distinct values, at least one")
    clean = [("all", 0.0)] if 0 in scales else []
    return clean + [(c, float(s)) for c in components for s in scales if s > 0]


def level_batch(levels: Sequence[tuple[str, float]], episodes: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """The batch of a levels x episodes evaluation, level-major (row k * episodes + i is episode
    i of level k).

    Returns:
        (episode [B] int, the episode index within its level; scales [B, 3] the per-component
        noise factors, dexjax.sim.noise.component_scale), B = len(levels) * episodes.
    """
    if episodes < 1:
        raise ValueError(f"episodes per level is {episodes!r}; expected >= 1")
    ids = np.tile(np.arange(episodes), len(levels))
    scales = np.repeat(np.stack([noise.component_scale(s, c) for c, s in levels]), episodes, 0)
    return ids, scales.astype(np.float32)


def make_level_episodes(policy, env_cfg, eval_cfg: EvalConfig, m=None) -> Callable:
    """episodes(policy, keys [B], scales [B, 3]) -> per-episode metrics dict of [B] numpy arrays:
    dexjax.evaluate.backends.make_mjx_episodes with each episode's noise factors (COMPONENTS
    order) an input instead of ``env_cfg.noise_scale``; one compiled program over the batch,
    spread over every visible device. ``eval_cfg.noise`` is not used; its blend is, as by every
    other evaluation."""
    from dexjax.sim import env as senv  # MJX: imported when used, as in backends

    m = senv.make_mjx_model(env_cfg) if m is None else m
    episode = mjx_episode_fn(policy, env_cfg, m, eval_cfg.num_steps or env_cfg.episode_len,
                             eval_cfg.real_robot, eval_cfg.blend)
    run = make_sharded(episode, num_shared=1)
    return lambda pol, keys, scales, timings=None: run(
        ((pol.params, pol.norm, pol.decoder_params),), (np.asarray(keys), np.asarray(scales)),
        timings)


def level_name(level: tuple[str, float]) -> str:
    """The config column of a level's rows, e.g. "pos/noise=2"."""
    component, scale = level
    return f"{component}/noise={scale:g}"


def evaluate_levels_mjx(policy, env_cfg, eval_cfg: EvalConfig,
                        levels: Sequence[tuple[str, float]], timings: dict | None = None,
                        episodes_fn: Callable | None = None, **extra) -> list[dict]:
    """Every episode of every level in one MJX call (``make_level_episodes``): rows of
    dexjax.evaluate.metrics with columns component and noise (+ ``extra``), level by level.
    ``timings`` (if given) receives compile_s and run_s."""
    fn = episodes_fn or make_level_episodes(policy, env_cfg, eval_cfg)
    ids, scales = level_batch(levels, eval_cfg.episodes)
    base = jax.random.PRNGKey(eval_cfg.seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(ids))
    res = {k: np.asarray(v) for k, v in jax.device_get(fn(policy, keys, scales, timings)).items()}
    n = eval_cfg.episodes
    rows = []
    for k, level in enumerate(levels):
        part = {name: v[k * n:(k + 1) * n] for name, v in res.items()}
        rows += episode_rows(part, level_name(level), eval_cfg.seed,
                             **{S.COMPONENT: level[0], S.NOISE: level[1]}, **extra)
    return rows


def evaluate_levels_c(policy, env_cfg, eval_cfg: EvalConfig,
                      levels: Sequence[tuple[str, float]], progress_desc: str = "",
                      **extra) -> list[dict]:
    """The levels one after the other on C MuJoCo (one environment, one jitted plan); the same
    rows as ``evaluate_levels_mjx``. ``progress_desc``: progress per episode, per level."""
    env = CEnv(env_cfg)
    plan = jax.jit(make_plan_fn(policy))
    rows = []
    for component, scale in levels:
        env.noise_mask = noise.component_scale(1.0, component)
        ev = dataclasses.replace(eval_cfg, noise=scale, keep_rollouts=0)
        desc = progress_desc and f"{progress_desc} {component} x{scale:g}"
        rows += evaluate_c(policy, env_cfg, ev, level_name((component, scale)), env=env,
                           plan_fn=plan, progress_desc=desc,
                           **{S.COMPONENT: component, S.NOISE: scale}, **extra)
    return rows


def evaluate_levels(policy, env_cfg, eval_cfg: EvalConfig, levels: Sequence[tuple[str, float]],
                    timings: dict | None = None, progress_desc: str = "", **extra) -> list[dict]:
    """Dispatch on ``eval_cfg.backend`` (``evaluate_levels_mjx`` or ``evaluate_levels_c``); rows
    carry component, noise, backend and real_robot columns (+ ``extra``). ``timings``: MJX only
    (compile_s, run_s); ``progress_desc``: C only."""
    extra = {S.BACKEND: eval_cfg.backend, S.REAL_ROBOT: eval_cfg.real_robot, **extra}
    if eval_cfg.backend == "mjx":
        return evaluate_levels_mjx(policy, env_cfg, eval_cfg, levels, timings=timings, **extra)
    return evaluate_levels_c(policy, env_cfg, eval_cfg, levels, progress_desc=progress_desc,
                             **extra)


def with_clean_points(agg: Sequence[Mapping]) -> list[dict]:
    """Aggregate rows (columns component, noise, ...) with the clean level's rows repeated as
    the scale-0 point of every other component's curve (same other columns), so that each curve
    starts at scale 0."""
    rows = [dict(r) for r in agg]
    others = list(dict.fromkeys(r[S.COMPONENT] for r in rows if r[S.COMPONENT] != "all"))
    clean = [r for r in rows if r[S.NOISE] == 0 and r[S.COMPONENT] == "all"]
    return rows + [{**r, S.COMPONENT: c} for r in clean for c in others]


def break_scale(curve: Sequence[Mapping]) -> float | None:
    """The scale at which one curve breaks (``BREAK_RULE``), or None when it does not within the
    curve's scales.

    Args:
        curve: aggregate rows of one policy and component (dexjax.evaluate.metrics.aggregate:
            noise, success_rate, success_rate_lo, success_rate_hi), the clean row (noise 0)
            included. A level without a success rate (nan) does not count as broken; nor does any
            level when the clean success_rate_lo is 0 (a NaN episode is a failure in the rate).

    Raises:
        ValueError: no noise-0 row, or several rows of one scale.
    """
    scales = [float(r[S.NOISE]) for r in curve]
    if len(set(scales)) != len(scales):
        raise ValueError(f"break_scale: noise scales {scales} repeat; give one policy and "
                         "component's curve")
    clean = [r for r in curve if float(r[S.NOISE]) == 0]
    if not clean:
        raise ValueError(f"break_scale: no clean (noise 0) row among scales {scales}")
    if not float(clean[0][S.SUCCESS_RATE_LO]) > 0:
        return None
    half = 0.5 * float(clean[0][S.SUCCESS_RATE])
    broken = [float(r[S.NOISE]) for r in curve
              if float(r[S.NOISE]) > 0 and float(r[S.SUCCESS_RATE_HI]) < half]
    return min(broken) if broken else None
