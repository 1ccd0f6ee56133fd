"""`dexjax vae train|analyze|cover`: train the chunk VAE on a prior (resuming from the last
checkpoint in --out), run the latent analysis of a trained VAE on one trajectory, or measure how
well its decoder covers a demo dataset (dexjax.evaluate.cover)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dexjax.commands import (
    add_config_flags,
    existing_path,
    nonnegative_int,
    output_file,
    output_folder,
)
from dexjax.configs import UsageError, dataclass_from_args, from_dict
from dexjax.results import atomic_write_text


def register(subparsers) -> None:
    from dexjax.evaluate.cover import CoverConfig
    from dexjax.models.vae import VAEConfig
    from dexjax.train.vae_config import TrainConfig

    p = subparsers.add_parser("vae", help="train / analyse the chunk VAE")
    sub = p.add_subparsers(dest="vae_command", required=True)
    t = sub.add_parser("train", help="train the VAE on a prior; resumes from --out if it holds one")
    t.add_argument("--prior", required=True, type=existing_path,
                   help="prior folder (dexjax prior build)")
    t.add_argument("--out", required=True, type=output_folder,
                   help="results folder (config, metrics, checkpoints)")
    t.add_argument("--stop-after", type=nonnegative_int, default=None, help="stop after this many steps")
    add_config_flags(t, VAEConfig)
    add_config_flags(t, TrainConfig)
    t.set_defaults(func=_train)
    a = sub.add_parser("analyze", help="sliding-window latents, PCA and chained reconstruction")
    _add_vae_flag(a)
    a.add_argument("--trajectory", required=True, type=existing_path,
                   help="a Trajectory file (e.g. dexjax retarget)")
    a.add_argument("--out", required=True, type=output_folder,
                   help="folder for the figure and the summary")
    a.add_argument(
        "--hand-only",
        action="store_true",
        help="keep the wrist of the input (e.g. a sequence without wrist motion)",
    )
    a.set_defaults(func=_analyze)
    c = sub.add_parser("cover", help="decoder floor (best z per chunk) and decoded open-loop "
                                     "replay of the validated demos, with the prior's coverage")
    _add_vae_flag(c)
    c.add_argument("--demos", required=True, type=existing_path,
                   help="demos folder (dexjax demos make)")
    c.add_argument("--prior", default=None, type=existing_path,
                   help="the prior the VAE was trained on (default: the one its config names)")
    c.add_argument("--out", required=True, type=output_file, help="the JSON report to write")
    add_config_flags(c, CoverConfig)
    c.set_defaults(func=_cover)


def _add_vae_flag(parser: argparse.ArgumentParser) -> None:
    """--vae: the trained VAE a sub-command reads."""
    parser.add_argument("--vae", required=True, type=existing_path,
                        help="results folder of `dexjax vae train`")


def _train(args: argparse.Namespace) -> int:
    from dexjax.models.vae import VAEConfig
    from dexjax.train.vae_config import TrainConfig
    from dexjax.train.vae_loop import train_vae

    vae_base, train_base = VAEConfig(), TrainConfig()
    saved = Path(args.out) / "config.json"
    if saved.exists():  # resuming: unset flags keep the saved run's values
        data = json.loads(saved.read_text())
        vae_base, train_base = (
            from_dict(VAEConfig, data["vae"]),
            from_dict(TrainConfig, data["train"]),
        )
    cfg = dataclass_from_args(vae_base, args)
    train_cfg = dataclass_from_args(train_base, args)
    _, metrics = train_vae(cfg, train_cfg, args.prior, args.out, stop_after=args.stop_after)
    print(json.dumps(metrics, indent=2))
    return 0


def _analyze(args: argparse.Namespace) -> int:
    from dexjax.analysis.latent import analyze_trajectory

    summary = analyze_trajectory(args.vae, args.trajectory, args.out, hand_only=args.hand_only)
    print(json.dumps(summary, indent=2))
    return 0


def _cover(args: argparse.Namespace) -> int:
    import dataclasses

    from dexjax.evaluate.cover import CoverConfig, cover_report, format_cover
    from dexjax.sim.demos import load_demos, task_config
    from dexjax.train.vae_checkpoint import load_vae

    out = Path(args.out)
    if out.suffix != ".json" or not out.parent.is_dir():
        raise UsageError(f"--out {out}: expected a .json file in an existing folder")
    vae = load_vae(args.vae)
    prior = args.prior or json.loads((Path(args.vae) / "config.json").read_text()).get("prior")
    if not prior:
        raise UsageError(f"{args.vae}: its config names no prior; pass --prior DIR")
    demos, index = load_demos(args.demos)
    cfg = dataclass_from_args(CoverConfig(), args)
    policy = dataclasses.replace(cfg.policy, chunk_len=vae.cfg.chunk_len,
                                 chunk_frame=vae.cfg.chunk_frame, latent_dim=vae.cfg.latent_dim)
    report = cover_report(prior, vae, demos, task_config(index),
                          dataclasses.replace(cfg, policy=policy))
    atomic_write_text(out, json.dumps(report, indent=2) + "\n")
    print(format_cover(report))
    return 0
