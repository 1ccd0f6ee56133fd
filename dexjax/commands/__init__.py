"""dexjax.commands: one module per `dexjax` command, and what their parsers share: config flags
with the choices of enumerated fields, and argparse types that check paths while the command line
is read (before any work starts)."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from dexjax.configs import add_dataclass_args


def config_choices() -> dict[tuple[type, str], tuple[str, ...]]:
    """(config dataclass, field) -> the values that string field accepts."""
    from dexjax.evaluate.backends import BACKENDS, EvalConfig
    from dexjax.models.policy import HEADS, PolicyConfig
    from dexjax.models.vae import VAEConfig
    from dexjax.presets import SCALES, QuickstartConfig
    from dexjax.spaces import CHUNK_FRAMES, OBJECT_INPUTS, STATE_SOURCES
    from dexjax.train.policy_config import EPOCH_UNITS, LR_SCHEDULES, PolicyTrainConfig

    return {
        (QuickstartConfig, "scale"): SCALES,
        (EvalConfig, "backend"): BACKENDS,
        (PolicyConfig, "head"): HEADS,
        (PolicyConfig, "chunk_frame"): CHUNK_FRAMES,
        (PolicyConfig, "state_source"): STATE_SOURCES,
        (PolicyConfig, "object_input"): tuple(OBJECT_INPUTS),
        (PolicyTrainConfig, "epoch_unit"): EPOCH_UNITS,
        (PolicyTrainConfig, "lr_schedule"): LR_SCHEDULES,
        (VAEConfig, "chunk_frame"): CHUNK_FRAMES,
    }


def add_config_flags(parser, cls: type, prefix: str = "", base=None) -> None:
    """``dexjax.configs.add_dataclass_args`` with the choices of ``config_choices``."""
    add_dataclass_args(parser, cls, prefix, base, config_choices())


def positive_float(text: str) -> float:
    """argparse type of a finite number > 0 (a duration, a rate): the error names the text."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0")
    return v


def nonnegative_int(text: str) -> int:
    """argparse type of an int >= 0 (a count): the error names the text."""
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an int >= 0")
    return v


def existing_path(text: str) -> str:
    """argparse type of an input file or folder: ``text``, or an error naming it when nothing is
    there (a mistyped input is never created by the command)."""
    if not Path(text).exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file or folder")
    return text


def output_folder(text: str) -> str:
    """argparse type of a folder a command writes into (created when missing): ``text``, or an
    error when it is an existing file or cannot be created or written."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is an existing file; expected a folder")
    _check_writable(path, text)
    return text


def output_file(text: str) -> str:
    """argparse type of a file a command writes (its folder created when missing): ``text``, or
    an error when it is an existing folder or its folder cannot be created or written."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is an existing folder; expected a file")
    _check_writable(path.parent, text)
    return text


def _check_writable(folder: Path, text: str) -> None:
    """The nearest existing folder of ``folder`` (itself or an ancestor) must be a writable
    folder; the error names ``text`` (the path as given) and the culprit."""
    for p in (folder, *folder.parents):  # exists() is False for these: mkdir would fail late
        if p.is_symlink() and not p.exists():
            raise argparse.ArgumentTypeError(f"{text}: {p} is a symlink to nothing (broken, or "
                                             "a loop); expected a folder")
    existing = next(p for p in (folder, *folder.parents) if p.exists())  # "/" or "." at last
    if not existing.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text}: {existing} is not writable")
