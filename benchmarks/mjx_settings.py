"""The MJX settings study: each physics setting's speed and its effect on the demos' replay verdicts.

A variant is a change of the task's physics settings (EnvConfig's substeps, solver, iterations,
ls_iterations, MJX contact caps) and/or of the scene's contact pairs (CONTACT_EDITS). Under each
variant every demo of a dataset is replayed open loop in MJX from its first action with the cube
at its recorded start: one jitted, vmapped program over ``--batch`` worlds (the demos tiled), its
wall time giving the variant's speed, its first worlds the demos' verdicts.

A demo's verdict is the validation rule of dexjax.sim.demos: ``lifted`` (the cube rose more than
lift_height), ``placed`` (its final position within validate_tol of the recorded final
position) and ``nan``; ``passed`` = lifted and placed and no NaN. The reference is the same
replay in C MuJoCo (float64, the scene's own settings: what validated the demos), in the same run.
A variant is kept when every demo's verdict equals C MuJoCo's. Last, the kept variants that are
faster than the default (control steps/s, i.e. simulated time per second, so substeps compare)
are combined and the combination is checked the same way.

    python benchmarks/mjx_settings.py --num-demos 3 --batch 3 --variants default iterations=3
    python benchmarks/mjx_settings.py --demos DIR --batch 2048 --budget-s 210     # one GPU
    JAX_ENABLE_X64=1 python benchmarks/mjx_settings.py --demos DIR --batch 2048 --variants default

MJX runs in float32 unless JAX_ENABLE_X64=1 (then the model and state are float64: the last
command gives float64's speed and verdicts, to set against the float32 default's).

``--demos`` takes a dataset folder (make_demos / the quickstart's ``demos/``); without it the
demos are made (DemosConfig(num=--num-demos)) into ``--demos-cache`` and reused from there.
Ends with one JSON line (benchmarks/common.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import typing
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import physics_setting, print_result

from dexjax import schema as S
from dexjax.hand.model import load_scene_mjmodel
from dexjax.sim import env as E
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig

VERDICT_KEYS = ("lifted", "placed", "nan", "passed")


def _no_hand_table(mm: mujoco.MjModel) -> None:
    """The table collides with the cube only: its contype 1 -> 4 (a pair collides when either
    geom's contype shares a bit with the other's conaffinity; the cube has conaffinity 1, the
    hand geoms contype 2 and the table conaffinity 1)."""
    mm.geom_contype[mm.geom("table").id] = 4


def _no_hand_self(mm: mujoco.MjModel) -> None:
    """No hand-hand contacts: conaffinity bit 2 cleared on every geom (only the thumb's geoms
    have it, assets/hand_defaults.xml; the hand geoms have contype 2)."""
    mm.geom_conaffinity[:] &= ~2


CONTACT_EDITS = {"no_hand_table": _no_hand_table, "no_hand_self": _no_hand_self}
"""Contact-pair variants: name -> an in-place edit of a copy of the scene's C model."""

DEFAULT_VARIANTS = (
    "default",
    "iterations=4", "iterations=2", "ls_iterations=4",
    "max_geom_pairs=12", "max_contact_points=24",
    "contacts=no_hand_table", "contacts=no_hand_self",
    "solver=CG", "substeps=4",
)  # fmt: skip
"""The study's variants, ``default`` first (the baseline every speed is compared with): ten, as
tracing one takes ~10 s of Python (more levels: --variants, e.g. iterations=3 ls_iterations=2
max_contact_points=32 substeps=6). The
scene's caps (assets/scene.xml): max_geom_pairs 24 trims the capsule-box (25) and
capsule-capsule (82) pair groups, max_contact_points 48 the 128 contacts the pairs could emit."""


@dataclasses.dataclass(frozen=True)
class Variant:
    """One setting of the study.

    Attributes:
        name: how it was written, e.g. "iterations=3,ls_iterations=4" or "default".
        env: EnvConfig field -> value.
        contacts: names of CONTACT_EDITS applied to the scene.
    """

    name: str
    env: tuple[tuple[str, typing.Any], ...] = ()
    contacts: tuple[str, ...] = ()


def parse_variant(text: str) -> Variant:
    """"default" or comma-separated ``key=value`` (EnvConfig physics fields, or
    ``contacts=<CONTACT_EDITS name>``) -> Variant. Raises ValueError naming a bad key or value."""
    if text == "default":
        return Variant("default")
    env, contacts = {}, []
    for item in text.split(","):
        key, _, value = item.partition("=")
        if key != "contacts":
            env.update([physics_setting(item, f"variant {text!r}")])
        elif value not in CONTACT_EDITS:
            raise ValueError(f"variant {text!r}: contacts={value!r}; expected one of "
                             f"{sorted(CONTACT_EDITS)}")
        else:
            contacts.append(value)
    return Variant(text, tuple(sorted(env.items())), tuple(sorted(set(contacts))))


def variant_model(v: Variant, task: EnvConfig) -> tuple[EnvConfig, mujoco.MjModel]:
    """(the task's EnvConfig with v's settings (validated there), the scene's C model with v's
    contact edits)."""
    cfg = dataclasses.replace(task, **dict(v.env))
    mm = load_scene_mjmodel()
    for name in v.contacts:
        CONTACT_EDITS[name](mm)
    return cfg, mm


def verdicts(lifted, nan, final_pos, recorded_final, tol: float) -> dict[str, np.ndarray]:
    """The validation rule of dexjax.sim.demos on n replays.

    Args:
        lifted, nan: bool [n]; final_pos, recorded_final: [n, 3] m; tol: m, validate_tol.

    Returns:
        VERDICT_KEYS -> bool [n], and "final_err" [n] m (replayed to recorded final position).
    """
    err = np.linalg.norm(np.asarray(final_pos, float) - np.asarray(recorded_final, float), axis=1)
    lifted, nan = np.asarray(lifted, bool), np.asarray(nan, bool)
    placed = err < tol
    return {"lifted": lifted, "placed": placed, "nan": nan, "passed": lifted & placed & ~nan,
            "final_err": err}


@dataclasses.dataclass(frozen=True)
class DemoSet:
    """Demos of one dataset, as replay inputs.

    Attributes:
        names: [n] demo names.
        actions: [n, T, 25] float32; cubes: [n, 3] m, recorded cube starts.
        recorded_final: [n, 3] m, recorded final cube positions.
        task: the dataset's EnvConfig (task_config); tol: m, its validate_tol.
    """

    names: tuple[str, ...]
    actions: np.ndarray
    cubes: np.ndarray
    recorded_final: np.ndarray
    task: EnvConfig
    tol: float


def load_demo_set(directory: str | Path) -> DemoSet:
    """Every demo of a dataset folder, failed ones included (their verdicts must hold too)."""
    from dexjax.sim.demos import load_demos, task_config

    demos, index = load_demos(directory, include_failed=True)
    return DemoSet(
        names=tuple(d.meta.get("name", str(i)) for i, d in enumerate(demos)),
        actions=np.stack([d.actions for d in demos]).astype(np.float32),
        cubes=np.stack([d.object_pose[0, :3] for d in demos]),
        recorded_final=np.stack([d.object_pose[-1, :3] for d in demos]),
        task=task_config(index), tol=float(index["config"]["validate_tol"]))


def c_verdicts(demos: DemoSet) -> dict[str, np.ndarray]:
    """Verdicts of the demos replayed in C MuJoCo (CEnv.replay) under the dataset's task."""
    env = CEnv(demos.task)
    lifted, nan, final = [], [], []
    for a, c in zip(demos.actions.astype(np.float64), demos.cubes):
        _, _, met = env.replay(a, cube_pos=c, start=a[0])
        lifted.append(met[S.LIFTED])
        nan.append(met[S.NAN])
        final.append(env.measure()[1][:3])
    return verdicts(lifted, nan, final, demos.recorded_final, demos.tol)


def replay_fn(cfg: EnvConfig):
    """A jitted ``(m, actions [B, T, 25], cubes [B, 3]) -> (final cube position [B, 3],
    lifted [B], nan [B])``: each world reset at its first action and cube start, then the
    actions replayed open loop (env.rollout). m is an argument, so variants that differ only in
    the model's traced fields share one compiled program."""

    def one(m, actions, cube):
        s = E.reset(m, cfg, jax.random.PRNGKey(0), cube_pos=cube, start=actions[0])
        s, _ = E.rollout(m, cfg, s, actions)
        met = E.episode_metrics(cfg, s)
        return s.data.qpos[s.ids.cube_qadr:s.ids.cube_qadr + 3], met[S.LIFTED], met[S.NAN]

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def tiled_inputs(demos: DemoSet, batch: int) -> tuple[jax.Array, jax.Array]:
    """(actions [batch, T, 25], cubes [batch, 3]): the demos repeated to ``batch`` worlds (world
    i is demo i mod n)."""
    n = len(demos.names)
    if batch < n:
        raise ValueError(f"batch is {batch}; expected at least the {n} demos")
    idx = np.arange(batch) % n
    return jnp.asarray(demos.actions[idx]), jnp.asarray(demos.cubes[idx], jnp.float32)


def lower_variant(v: Variant, demos: DemoSet, inputs: tuple) -> tuple[EnvConfig, tuple, object]:
    """(v's EnvConfig, the replay's arguments, its jax Lowered program) for the tiled inputs."""
    cfg, mm = variant_model(v, demos.task)
    args = (E.make_mjx_model(cfg, mm), *inputs)
    return cfg, args, replay_fn(cfg).lower(*args)


def run_variant(v: Variant, cfg: EnvConfig, compiled, args: tuple, compile_s: float,
                demos: DemoSet, ref: dict) -> dict:
    """Run one compiled replay (timed) and judge its verdicts against ``ref``'s."""
    n = len(demos.names)
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    run_s = time.perf_counter() - t0
    final, lifted, nan = (np.asarray(x)[:n] for x in out)
    ver = verdicts(lifted, nan, final, demos.recorded_final, demos.tol)
    steps = args[1].shape[0] * args[1].shape[1]
    diff = changed(ver, ref)
    return {
        "variant": v, "name": v.name, "kept": not diff, "compile_s": compile_s, "run_s": run_s,
        "ctrl_per_s": steps / run_s, "physics_per_s": steps * cfg.substeps / run_s,
        "changed": [f"{demos.names[i]}:{k}" for i, k in diff],
        "passed": int(ver["passed"].sum()), "lifted": int(ver["lifted"].sum()),
        "max_final_err_mm": 1e3 * float(ver["final_err"].max()), "final": final,
    }


def study(variants: list[Variant], demos: DemoSet, ref: dict, batch: int, budget_s: float,
          min_gain: float, t_start: float) -> tuple[list[dict], list[str]]:
    """Every variant traced in turn, each compiled in its own thread as soon as it is traced
    (bench_sim.compile_parallel), then run one after the other; then the combination of the
    kept faster ones (``combine``). A trace or run that would end after ``budget_s`` (from
    ``t_start``, estimated from the previous one) is skipped.

    Returns:
        (one row per variant run, names of the variants skipped).
    """
    from bench_sim import compile_parallel

    inputs = tiled_inputs(demos, batch)
    lowered, skipped = [], []

    def lower_all():
        last = 0.0
        for v in variants:
            if lowered and time.perf_counter() - t_start + last > budget_s:
                skipped.append(v.name)
                continue
            t0 = time.perf_counter()
            cfg, args, lo = lower_variant(v, demos, inputs)
            last = time.perf_counter() - t0
            lowered.append((v, cfg, args, last))
            yield lo

    compiled = compile_parallel(lower_all())
    print(f"traced {len(lowered)} variants ({sum(x[3] for x in lowered):.0f} s) and compiled "
          f"them concurrently by {time.perf_counter() - t_start:.0f} s", flush=True)
    rows = []
    for (v, cfg, args, _), (fn, compile_s) in zip(lowered, compiled):
        if rows and time.perf_counter() - t_start + rows[-1]["run_s"] > budget_s:
            skipped.append(v.name)
            continue
        rows.append(run_variant(v, cfg, fn, args, compile_s, demos, ref))
        r = rows[-1]
        print(f"  {r['name']}: {r['physics_per_s']:,.0f} physics steps/s, run {r['run_s']:.1f} s, "
              f"kept {r['kept']}", flush=True)
    combo = combine(rows, min_gain)
    if combo is not None:
        need = (max(x[3] for x in lowered) + max(r["compile_s"] for r in rows)
                + max(r["run_s"] for r in rows))
        if time.perf_counter() - t_start + need > budget_s:
            skipped.append(combo.name)
        else:
            cfg, args, lo = lower_variant(combo, demos, inputs)
            ((fn, compile_s),) = compile_parallel([lo])
            rows.append(run_variant(combo, cfg, fn, args, compile_s, demos, ref))
    return rows, skipped


def changed(v: dict, ref: dict) -> list[tuple[int, str]]:
    """(demo index, verdict key) where v's verdict differs from ref's."""
    return [(i, k) for k in VERDICT_KEYS for i in np.nonzero(v[k] != ref[k])[0]]


def combine(rows: list[dict], min_gain: float) -> Variant | None:
    """The kept variants at least ``min_gain`` faster than the default, merged into one (per
    setting the fastest kept value; contact edits united); None when there is none."""
    base = rows[0]["ctrl_per_s"]
    env, contacts = {}, set()
    for r in sorted(rows[1:], key=lambda r: -r["ctrl_per_s"]):
        if not r["kept"] or r["ctrl_per_s"] < (1 + min_gain) * base:
            continue
        v = r["variant"]
        for k, val in v.env:
            env.setdefault(k, val)
        contacts |= set(v.contacts)
    if not env and not contacts:
        return None
    text = ",".join([f"{k}={val}" for k, val in sorted(env.items())]
                    + [f"contacts={c}" for c in sorted(contacts)])
    return parse_variant(text) if len(env) + len(contacts) > 1 else None


def _table(rows: list[dict], base: float) -> None:
    print(f"{'variant':46s} {'compile s':>9s} {'run s':>7s} {'physics/s':>11s} {'ctrl/s':>9s} "
          f"{'x default':>9s} {'passed':>6s} {'kept':>5s}  changed verdicts")
    for r in rows:
        print(f"{r['name']:46s} {r['compile_s']:9.1f} {r['run_s']:7.2f} {r['physics_per_s']:11,.0f} "
              f"{r['ctrl_per_s']:9,.0f} {r['ctrl_per_s'] / base:9.2f} {r['passed']:6d} "
              f"{'yes' if r['kept'] else 'NO':>5s}  {', '.join(r['changed']) or '-'}", flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--demos", type=Path, help="a demo dataset folder (default: make them)")
    p.add_argument("--num-demos", type=int, default=6, help="demos to make without --demos")
    p.add_argument("--demos-cache", type=Path, default=Path("results/mjx_settings/demos"))
    p.add_argument("--batch", type=int, default=None,
                   help="MJX worlds per replay (the demos tiled; default: the number of demos)")
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    p.add_argument("--min-gain", type=float, default=0.03,
                   help="a kept variant joins the combination when this much faster than default")
    p.add_argument("--budget-s", type=float, default=float("inf"),
                   help="skip a run that would end after this many seconds from the start "
                        "(listed as not run)")
    args = p.parse_args(argv)
    variants = [parse_variant(t) for t in args.variants]
    if variants[0].name != "default":
        variants.insert(0, Variant("default"))
    t_start = time.perf_counter()

    directory = args.demos
    if directory is None:
        directory = args.demos_cache
        if not (directory / "index.json").is_file():
            from dexjax.retarget import retarget_batch
            from dexjax.sim.demos import DemosConfig, make_demos

            make_demos(DemosConfig(num=args.num_demos), directory, retarget_batch)
    demos = load_demo_set(directory)
    n, T = demos.actions.shape[:2]
    batch = args.batch or n
    dev = jax.devices()[0]
    precision = "float64" if jax.config.jax_enable_x64 else "float32"
    print(f"device: {dev.platform} {dev.device_kind}; MJX in {precision}; {n} demos of {T} "
          f"control steps from {directory}; batch {batch}", flush=True)
    t0 = time.perf_counter()
    ref = c_verdicts(demos)
    c_s = time.perf_counter() - t0
    print(f"C MuJoCo reference: {int(ref['passed'].sum())} of {n} passed "
          f"({int(ref['lifted'].sum())} lifted), {n * T / c_s:,.0f} control steps/s in one "
          f"process", flush=True)

    rows, skipped = study(variants, demos, ref, batch, args.budget_s, args.min_gain, t_start)
    base = rows[0]["ctrl_per_s"]
    _table(rows, base)
    if skipped:
        print("not run (budget): " + ", ".join(skipped))
    if not rows[0]["kept"]:
        print("NOTE: the default MJX settings change verdicts against C MuJoCo: "
              + ", ".join(rows[0]["changed"]))
    kept = [r for r in rows if r["kept"]]
    best = max(kept, key=lambda r: r["ctrl_per_s"]) if kept else rows[0]
    sub_default = demos.task.substeps
    print_result(
        "mjx_settings",
        best["ctrl_per_s"] * sub_default,
        {"mjx_default": rows[0]["physics_per_s"]},
        accuracy={
            "reference": "C MuJoCo replay of every demo (the validation's settings)",
            "c_passed": int(ref["passed"].sum()), "demos": n,
            "variants": {r["name"]: {"kept": r["kept"], "changed": r["changed"],
                                     "passed": r["passed"],
                                     "max_final_err_mm": r["max_final_err_mm"],
                                     "mjx_vs_default_final_mm": 1e3 * float(np.linalg.norm(
                                         r["final"] - rows[0]["final"], axis=1).max())}
                         for r in rows},
        },
        settings={
            "unit": "physics steps/s at the default timestep (control steps/s x "
                    f"{sub_default}), replaying the demos",
            "batch": batch, "demos": n, "control_steps": T, "best": best["name"],
            "precision": precision,
            "per_variant": {r["name"]: {"physics_per_s": r["physics_per_s"],
                                        "ctrl_per_s": r["ctrl_per_s"], "run_s": r["run_s"],
                                        "compile_s": r["compile_s"]} for r in rows},
            "not_run": skipped,
        },
    )


if __name__ == "__main__":
    main()
