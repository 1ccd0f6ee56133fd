"""`dexjax quickstart`: the whole pipeline on the built-in defaults (dexjax.pipeline)."""

from __future__ import annotations

import argparse
import dataclasses
import time

from dexjax.commands import add_config_flags, output_folder
from dexjax.configs import dataclass_from_args


def register(sub: argparse._SubParsersAction) -> None:
    from dexjax.presets import QuickstartConfig, quickstart_config

    p = sub.add_parser("quickstart", help="run the whole pipeline on the built-in defaults",
                       description=__doc__ + " The defaults shown are those of --scale default; "
                       "--scale sets every size from its preset, and a flag changes one value.")
    p.add_argument("--out", default="results/quickstart", type=output_folder,
                   help="results folder (resumes) (default: results/quickstart)")
    add_config_flags(p, QuickstartConfig, base=quickstart_config("default"))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dexjax.configs import UsageError, given_fields
    from dexjax.hand.model import REAL_SEQUENCE, asset_path
    from dexjax.pipeline import run_quickstart
    from dexjax.presets import apply_method, check_method_flags, quickstart_config

    base = quickstart_config(args.scale or "default")
    if not base.real_sequence:  # the real sequence shipped with dexjax (assets/data/)
        base = dataclasses.replace(base, real_sequence=str(asset_path(REAL_SEQUENCE)))
    try:  # the method word first (an unknown one is refused), then the flags, which it forbids
        base = apply_method(base, args.method or "default")
        cfg = dataclass_from_args(base, args)
        check_method_flags(cfg, given_fields(cfg, args), cfg.method)
    except ValueError as e:
        raise UsageError(str(e)) from None
    t0 = time.perf_counter()
    run_quickstart(cfg, args.out)
    print(f"\nquickstart finished in {time.perf_counter() - t0:.0f} s; results in {args.out}")
    return 0
