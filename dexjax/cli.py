"""Latent-space imitation learning for a dexterous robot hand with JAX and MuJoCo: record and
retarget human hand motion, build a motion prior, train the chunk VAE, make task demonstrations
and evaluate trained policies (`dexjax quickstart` runs the whole method).

`dexjax <command>` is a thin front end: each command lives in dexjax/commands/<name>.py and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a function of the parsed args.
An error is printed as one line, ``dexjax: error: ...``, with exit code 2 for a bad command line
(dexjax.configs.UsageError, argparse's errors) and 1 for a failed run; ``dexjax --debug ...``
shows its traceback instead. Ctrl-C prints one line too, and exits with 130."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from dexjax.configs import UsageError
from dexjax.gl import set_default_gl_backend

COMMANDS = ("quickstart", "render", "retarget", "prior", "vae", "demos", "record", "evaluate",
            "lerobot")  # modules; lerobot.py adds `export` and `import`


class Parser(argparse.ArgumentParser):
    """An ArgumentParser (and, through add_subparsers, every command's) whose errors raise
    UsageError for ``main`` to print, instead of printing the whole usage and exiting."""

    def error(self, message: str):
        raise UsageError(f"{message} (see `{self.prog} --help`)")


def build_parser() -> argparse.ArgumentParser:
    set_default_gl_backend()  # before any command imports mujoco
    parser = Parser(prog="dexjax", description=__doc__.split("\n\n")[0],
                    epilog="`dexjax <command> --help` lists a command's flags.")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (default: one line)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"dexjax.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"dexjax.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


def enable_compile_cache() -> None:
    """JAX's persistent compilation cache (~/.cache/dexjax-jax, or $DEXJAX_JAX_CACHE): the second
    run of a command skips most compiles (retargeting, MJX rollouts), unless the user set one."""
    import jax

    if not jax.config.jax_compilation_cache_dir:
        path = os.environ.get("DEXJAX_JAX_CACHE", str(Path.home() / ".cache" / "dexjax-jax"))
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def error_line(error: Exception) -> str:
    """``dexjax: error: <message>`` on one line. The message names the exception's type unless
    it is a usage, value or OS error (their messages say what was wrong with which input)."""
    text = " ".join(str(error).split())
    if not isinstance(error, (ValueError, OSError)) or not text:
        text = f"{type(error).__name__}: {text}" if text else type(error).__name__
    return f"dexjax: error: {text}"


def main(argv: list[str] | None = None) -> int:
    """Run one command line; returns the exit code (module docstring: errors and ``--debug``)."""
    try:
        args = build_parser().parse_args(argv)
    except UsageError as e:
        print(error_line(e), file=sys.stderr)
        return 2
    enable_compile_cache()
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:  # Ctrl-C: no traceback; every results folder resumes
        if args.debug:
            raise
        print(f"dexjax: interrupted; resume with the same command (`dexjax {args.command} ...`)",
              file=sys.stderr)
        return 130
    except Exception as e:
        if args.debug:
            raise
        if isinstance(e, UsageError):
            print(error_line(e), file=sys.stderr)
            return 2
        print(f"{error_line(e)} (`dexjax --debug {args.command} ...` shows the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
