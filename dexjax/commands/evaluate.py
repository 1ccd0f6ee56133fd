"""`dexjax evaluate`: closed-loop episodes of a trained policy (Algorithm 1) on MJX or C MuJoCo.

    dexjax evaluate --policy results/quickstart/policy_latent/seed0 --episodes 256 --noise 1.0 \\
        --backend mjx --out DIR

runs the task the policy was trained for (the task.json saved beside its config.json: the demos'
goal, start pose and episode length; ``--demos DIR``: that dataset's task instead), writes
DIR/config.json (the configs used), DIR/tables/episodes.csv (one row per episode),
DIR/tables/aggregate.csv (means with 95% bootstrap intervals; NaN episodes counted apart) and
prints the aggregate. The flags of EvalConfig and EnvConfig (as --env.<field>) are built from the
dataclasses; --noise and --env.noise-scale are one setting.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from dexjax import schema as S
from dexjax.commands import add_config_flags, existing_path, output_folder
from dexjax.configs import UsageError, dataclass_from_args


def register(subparsers) -> None:
    from dexjax.evaluate.backends import EvalConfig
    from dexjax.sim.task import EnvConfig

    p = subparsers.add_parser(
        "evaluate",
        help="closed-loop evaluation of a trained policy",
        description=__doc__.split("\n")[0],
    )
    p.add_argument("--policy", required=True, type=existing_path,
                   help="a policy's results folder (its checkpoints/ and task.json), its "
                        "checkpoint folder, or one step folder of it (checkpoints/20)")
    p.add_argument("--out", default=None, type=output_folder,
                   help="results folder to write (default: none)")
    p.add_argument("--demos", default=None, type=existing_path,
                   help="demos folder: evaluate its task (goal and start pose from its index) "
                        "(default: the task saved with the policy)")
    p.add_argument("--name", default=None, help="config column of the rows (default: the head)")
    p.add_argument("--video", type=int, default=0, metavar="K",
                   help="write K episodes, successes and failures in turn, as captioned mp4 "
                        "(episode, head, noise, outcome) to <out>/videos/; needs --out and "
                        "--backend c, and keeps every episode in <out>/rollouts/ (default: 0)")
    add_config_flags(p, EvalConfig)
    task = p.add_argument_group(
        "task", "A flag changes one value of the task (saved with the policy, or --demos's), "
        "whose goal, start pose and episode length replace the scene's defaults shown here. "
        "--env.noise-scale is --noise: give one.")
    add_config_flags(task, EnvConfig, prefix="env.")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from dexjax.evaluate.backends import EvalConfig, run_evaluation
    from dexjax.evaluate.metrics import format_table
    from dexjax.results import check_output_folder
    from dexjax.train.policy_checkpoint import load_policy

    noise = one_noise(args.noise, getattr(args, "env.noise_scale"), EvalConfig().noise)
    eval_cfg = dataclass_from_args(EvalConfig(), args)
    if args.video:  # before any work
        reason = check_video_args(args.video, args.out, eval_cfg.backend)
        if reason is not None:
            print(f"dexjax evaluate: cannot write videos on this machine: {reason}",
                  file=sys.stderr)
            return 3
        eval_cfg = dataclasses.replace(eval_cfg,
                                       keep_rollouts=max(eval_cfg.keep_rollouts, eval_cfg.episodes))
    if args.out is not None:  # before any work; run_evaluation checks again and locks it
        check_output_folder(args.out, "evaluate")
    policy_dir, step = policy_step(args.policy)
    policy = load_policy(policy_dir, step)
    env_cfg = dataclass_from_args(task_for(policy_dir, args.demos), args, prefix="env.")
    eval_cfg = dataclasses.replace(eval_cfg, noise=noise)  # config.json records the noise used
    env_cfg = dataclasses.replace(env_cfg, noise_scale=noise)
    config = args.name or policy.cfg.policy.head
    _, agg = run_evaluation(policy, env_cfg, eval_cfg, args.out, config=config)
    print(format_table(agg, [S.CONFIG, S.NOISE, S.BACKEND, S.EPISODES, S.NAN_EPISODES,
                             S.FINAL_DIST, S.FINAL_DIST_LO, S.FINAL_DIST_HI, S.SUCCESS_RATE,
                             S.LIFTED_RATE, *S.MOTION_COLUMNS]))
    if args.video:
        for path in write_videos(args.out, config, args.video, policy.cfg.policy.head, env_cfg):
            print(f"video: {path}")
    return 0


def check_video_args(k: int, out: str | None, backend: str) -> str | None:
    """UsageError unless --video K can be honoured (K >= 0, --out, the C backend, which keeps
    episodes); then why no video can be made here (one line, dexjax.analysis.video), or None."""
    from dexjax.analysis.video import video_unavailable

    if k < 0:
        raise UsageError(f"--video {k}: expected a number of episodes >= 0")
    if out is None:
        raise UsageError("--video needs --out (the videos are written to <out>/videos/)")
    if backend != "c":
        raise UsageError(f"--video needs --backend c (the {backend} backend keeps no episodes "
                         "to replay)")
    return video_unavailable()


def write_videos(out: str, config: str, k: int, head: str, env_cfg) -> list:
    """K kept episodes of ``config``, successes and failures in turn, as captioned mp4s in
    <out>/videos/ (dexjax.analysis.video)."""
    from dexjax.analysis.video import evaluation_rollouts, pick_mixed, rollout_videos

    kept = evaluation_rollouts(out, config, env_cfg)
    for r in kept:
        r.meta[S.ROLLOUT_POLICY] = head
    chosen = [kept[i] for i in pick_mixed([bool(r.meta.get(S.SUCCESS)) for r in kept], k)]
    return rollout_videos(chosen, Path(out) / "videos")


def one_noise(noise: float | None, noise_scale: float | None, default: float) -> float:
    """The observation-noise factor of an evaluation: --noise or --env.noise-scale (the same
    setting; None = not given), ``default`` when neither is given. UsageError naming both when
    they disagree."""
    if noise is not None and noise_scale is not None and noise != noise_scale:
        raise UsageError(f"--noise {noise:g} and --env.noise-scale {noise_scale:g} disagree; both "
                         "set the observation-noise factor: give one")
    return next((v for v in (noise, noise_scale) if v is not None), default)


def policy_step(policy: str) -> tuple[str, int | None]:
    """(the folder to load, the step) of ``--policy``: a step folder ``P/checkpoints/20`` is step
    20 of ``P/checkpoints``; any other folder its latest step."""
    path = Path(policy)
    if path.name.isdigit() and path.parent.name == "checkpoints":
        return str(path.parent), int(path.name)
    return policy, None


def task_for(policy: str, demos: str | None):
    """The task (EnvConfig) to evaluate a policy on: that of the ``demos`` folder's index when
    given, else the one saved when the policy was trained (``saved_task``)."""
    from dexjax.configs import load_json
    from dexjax.evaluate.backends import env_config_for
    from dexjax.study import TASK_FILE
    from dexjax.sim.task import EnvConfig

    if demos is not None:
        return env_config_for(demos)
    path = saved_task(Path(policy))
    if path is None:
        raise UsageError(f"--policy {policy}: no {TASK_FILE} there (the task is saved beside "
                         "config.json when a policy is trained); pass --demos DIR, the demos it "
                         "was trained on (a quickstart's: its demos/ folder)")
    return load_json(EnvConfig, path)


def saved_task(policy: Path) -> Path | None:
    """The task file of a policy's results folder: ``policy`` itself, or its parent when
    ``policy`` is the checkpoint folder inside it; None when there is none."""
    from dexjax.study import TASK_FILE

    folders = [policy] if (policy / "checkpoints").is_dir() else [policy, policy.parent]
    return next((f / TASK_FILE for f in folders if (f / TASK_FILE).is_file()), None)
