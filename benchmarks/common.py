"""What every benchmark in benchmarks/ shares: the one JSON result line it ends with, and a policy
with random weights built through the project's own init functions.

The result line (one per run, the last line of stdout; run_gpu.sh collects them into
results.jsonl):

    {"bench": NAME, "device": ..., "ours_per_s": ..., "baselines": {NAME: per_s, ...},
     "accuracy": {...}, "settings": {...}}

A baseline's value is its rate in the same unit as ``ours_per_s`` (items per second, measured in
the same run), or a string saying why it has no number (e.g. "torch.compile failed: ...").

    from common import print_result          # scripts run as python benchmarks/bench_x.py
    print_result("sim", ours, {"c_pool_16": pool}, accuracy={...}, settings={...})
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from dexjax.models.vae import init_params
from dexjax.sim.task import EnvConfig
from dexjax.train.policy_checkpoint import TrainedPolicy
from dexjax.train.policy_data import Normalizer
from dexjax.train.policy_loop import init_state

__all__ = [
    "PHYSICS_FIELDS", "device_string", "physics_config", "physics_setting", "plain",
    "print_result", "random_policy", "result_line",
]  # fmt: skip

PHYSICS_FIELDS = ("substeps", "iterations", "ls_iterations", "solver", "max_geom_pairs",
                  "max_contact_points")
"""EnvConfig's physics fields a benchmark may set (``--physics``, mjx_settings.py's variants)."""


def physics_setting(item: str, context: str) -> tuple[str, Any]:
    """"key=value" of one PHYSICS_FIELDS field -> (key, value as the field's type: str for
    ``solver``, int otherwise). Raises ValueError naming ``context``, the item and what was
    expected. (EnvConfig validates the value itself.)"""
    key, sep, value = item.partition("=")
    if not sep:
        raise ValueError(f"{context}: {item!r} is not key=value")
    if key not in PHYSICS_FIELDS:
        raise ValueError(f"{context}: unknown key {key!r}; expected one of {PHYSICS_FIELDS}")
    if "str" in str(typing.get_type_hints(EnvConfig)[key]):
        return key, value
    try:
        return key, int(value)
    except ValueError:
        raise ValueError(f"{context}: {key}={value!r}; expected an int") from None


def physics_config(text: str, base: EnvConfig | None = None) -> EnvConfig:
    """``base`` (default EnvConfig()) with comma-separated physics settings, e.g.
    "iterations=2,ls_iterations=4" ("" or "default": unchanged)."""
    base = EnvConfig() if base is None else base
    if text in ("", "default"):
        return base
    return dataclasses.replace(base, **dict(physics_setting(i, text) for i in text.split(",")))


def device_string() -> str:
    """JAX's first device and the host's cores, e.g. "NVIDIA H100 80GB HBM3 (gpu), 16 CPU cores"
    (the format bench_retarget.py's line has always had)."""
    return f"{jax.devices()[0].device_kind} ({jax.default_backend()}), {os.cpu_count()} CPU cores"


def plain(x: Any) -> Any:
    """``x`` with numpy scalars and arrays turned into Python numbers and lists, tuples into
    lists and mapping keys into strings, recursively; non-finite floats become None (strict JSON
    has no NaN). Raises TypeError naming the type of anything JSON cannot hold."""
    if isinstance(x, Mapping):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    raise TypeError(f"a benchmark result holds a {type(x).__name__} ({x!r}); expected numbers, "
                    "strings, lists or dicts")


def _rate(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} is {v!r}; expected a rate in items/s (a number)")
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} is {v!r}; expected a finite rate > 0 items/s")
    return float(v)


def result_line(bench: str, ours_per_s: float | None, baselines: Mapping[str, float | str],
                accuracy: Mapping | None = None, settings: Mapping | None = None,
                device: str | None = None) -> dict:
    """The result as the dict the JSON line holds, keys in the schema's order.

    Args:
        bench: the benchmark's name ("retarget", "sim", "vae", "evaluate", ...).
        ours_per_s: our rate, items/s (> 0); None where this run did not measure it (say why
            in settings, e.g. bench_evaluate.py --skip-mjx).
        baselines: name -> rate in the same unit (> 0), or a string saying why it has none.
        accuracy: what makes the rates comparable (errors, agreement); {} where meaningless.
        settings: everything that made the figures (batch, sizes, threads, notes).
        device: default ``device_string()`` (JAX's first device).

    Raises:
        ValueError: an empty name, or a rate that is not finite and > 0.
        TypeError: a rate that is not a number; a value JSON cannot hold.
    """
    if not isinstance(bench, str) or not bench:
        raise ValueError(f"bench is {bench!r}; expected a non-empty name")
    base = {}
    for name, v in baselines.items():
        base[str(name)] = v if isinstance(v, str) else _rate(f"baselines[{name!r}]", v)
    return {
        "bench": bench,
        "device": device_string() if device is None else device,
        "ours_per_s": None if ours_per_s is None else _rate("ours_per_s", ours_per_s),
        "baselines": base,
        "accuracy": plain(dict(accuracy or {})),
        "settings": plain(dict(settings or {})),
    }


def print_result(bench: str, ours_per_s: float | None, baselines: Mapping[str, float | str],
                 accuracy: Mapping | None = None, settings: Mapping | None = None,
                 device: str | None = None) -> dict:
    """Print ``result_line(...)`` as one line of strict JSON (flushed) and return the dict; the
    arguments are ``result_line``'s."""
    line = result_line(bench, ours_per_s, baselines, accuracy, settings, device)
    print(json.dumps(line, allow_nan=False), flush=True)
    return line


def random_policy(train_cfg, vae_cfg=None):
    """A dexjax.train.policy_checkpoint.TrainedPolicy with random weights (``init_state``'s and
    the VAE's ``init_params``, each jitted: eager flax init of the paper-size policy takes minutes
    on a loaded 2-core CPU) and identity normalisation: what speed measurements need, since speed
    does not depend on the values.

    Args:
        train_cfg: a PolicyTrainConfig; its policy's head decides whether a VAE is needed.
        vae_cfg: the VAEConfig of the frozen decoder (latent head only; must match the policy's
            latent_dim, chunk_len and chunk_frame).
    """
    pc = train_cfg.policy
    if pc.head == "latent" and vae_cfg is None:
        raise ValueError("random_policy: the latent head needs a VAEConfig (vae_cfg=None given)")
    params = jax.jit(init_state, static_argnums=0)(train_cfg, jax.random.PRNGKey(0)).params
    ones = lambda n: np.ones(n, np.float32)
    zeros = lambda n: np.zeros(n, np.float32)
    a = pc.action_dim
    norm = Normalizer(zeros(a), ones(a), zeros(a), ones(a), zeros(pc.object_dim),
                         ones(pc.object_dim))
    if pc.head == "direct":
        return TrainedPolicy(train_cfg, params, norm)
    vae_params = jax.jit(init_params, static_argnums=0)(vae_cfg, jax.random.PRNGKey(1))
    return TrainedPolicy(train_cfg, params, norm, vae_cfg, vae_params)
