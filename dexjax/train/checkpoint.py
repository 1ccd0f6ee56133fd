"""Orbax checkpoints of a training run, shared by the VAE and the policy trainers.

A checkpoint directory holds one sub-folder per saved step. Each step stores named pytree items
(e.g. ``params``, ``opt_state``, ``extra`` = step, key, normalisation mean/std) and one JSON
``meta`` dict (the run's config and the shapes/dtypes of every saved leaf). Restoring against a
target checks those shapes first, so a mismatched checkpoint gives a ValueError that names the
leaves, and a corrupt one a ValueError that names the folder. Each step folder also holds
``dexjax_sha256.json``, the sha256 of every file orbax wrote there, checked before any item is
restored: a flipped byte that orbax would read as other numbers is refused, naming the folder (a
step saved by a dexjax before these checksums has none and loads unchecked). A save that runs
out of disk space is one OSError naming the folder and the space left, its partial step removed.
``open_run`` opens the checkpoints of a results folder (or the checkpoint folder itself) and
checks which trainer wrote them.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import re
import shutil
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from dexjax.results import atomic_write_text, sha256_file

# beside orbax's files in every step folder: {"files": {relative path: sha256}}
CHECKSUMS = "dexjax_sha256.json"


def tree_signature(tree: Any) -> dict[str, list]:
    """{leaf path: [shape..., dtype]} of a pytree (arrays or ShapeDtypeStructs)."""
    sig = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = leaf if hasattr(leaf, "shape") else np.asarray(leaf)
        sig[jax.tree_util.keystr(path)] = [list(arr.shape), str(np.dtype(arr.dtype))]
    return sig


def config_differences(saved: Mapping[str, Any], expected: Mapping[str, Any],
                       saved_in: str = "checkpoint") -> list[str]:
    """Human-readable differences between two config dicts (nested dicts compared by key);
    ``saved_in`` names where ``saved`` comes from ("checkpoint", "config.json")."""
    out = []
    for k in sorted(set(saved) | set(expected)):
        a, b = saved.get(k, "<missing>"), expected.get(k, "<missing>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out.extend(f"{k}.{d}" for d in config_differences(a, b, saved_in))
        elif a != b:
            out.append(f"{k}: {saved_in} {a!r} != requested {b!r}")
    return out


class Checkpointer:
    """Save and restore named pytree items plus a JSON meta dict, one folder per step.

    Args:
        directory: the checkpoint folder (created on first save).
        max_to_keep: how many of the latest steps to keep on disk.
    """

    def __init__(self, directory: str | Path, max_to_keep: int = 2):
        self.directory = Path(directory).absolute()
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False
            ),
        )

    def latest_step(self) -> int | None:
        """The last saved step, or None when the folder holds no checkpoint."""
        self._manager.reload()
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        self._manager.reload()
        return list(self._manager.all_steps())

    def save(self, step: int, items: Mapping[str, Any], meta: Mapping[str, Any]) -> None:
        """Write ``items`` (name -> pytree of arrays) and ``meta`` (JSON-able) as ``step``."""
        if "meta" in items:
            raise ValueError("Checkpointer.save: 'meta' is reserved for the JSON metadata")
        meta = {**meta, "items": {k: tree_signature(v) for k, v in items.items()}}
        args = {k: ocp.args.StandardSave(v) for k, v in items.items()}
        try:
            with _orbax_log_held() as held:
                self._manager.save(int(step),
                                   args=ocp.args.Composite(meta=ocp.args.JsonSave(meta), **args))
                self._manager.wait_until_finished()
            held.release()
        except Exception as e:
            if not _disk_full(e):
                raise
            self._remove_partial(int(step))
            raise OSError(errno.ENOSPC, f"checkpoint {self.directory}: the disk is full while "
                          f"saving step {int(step)} ({_free_space(self.directory)} free there); "
                          "free some space and run the same command again") from None
        step_dir = self.directory / str(int(step))
        atomic_write_text(step_dir / CHECKSUMS, json.dumps({"files": _file_hashes(step_dir)}))

    def verify(self, step: int) -> None:
        """Check the files of ``step`` against the checksums saved with them (a step without
        checksums, of an older dexjax, passes unchecked). Raises ValueError naming the folder
        and the first files that differ."""
        step_dir = self.directory / str(step)
        recorded = step_dir / CHECKSUMS
        if not recorded.is_file():
            return
        try:
            want = json.loads(recorded.read_text())["files"]
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"checkpoint {step_dir} is corrupt: its {CHECKSUMS} is unreadable "
                             f"({type(e).__name__})") from None
        have = _file_hashes(step_dir)
        bad = sorted(f for f, h in want.items() if have.get(f) != h)
        if bad:
            raise ValueError(
                f"checkpoint {step_dir} is corrupt: {len(bad)} of its {len(want)} files differ "
                f"from the checksums saved with them ({', '.join(bad[:3])}); restore the folder "
                "from a copy or train again")

    def _remove_partial(self, step: int) -> None:
        """Remove what a failed save of ``step`` left: orbax's temporary folder, or a step
        folder without checksums."""
        for p in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(p, ignore_errors=True)
        if (self.directory / str(step)).is_dir() and not (
                self.directory / str(step) / CHECKSUMS).exists():
            shutil.rmtree(self.directory / str(step), ignore_errors=True)

    def read_meta(self, step: int | None = None) -> tuple[int, dict]:
        """(step, meta) of ``step`` (default: the latest)."""
        step = self._resolve(step)
        try:
            out = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises many kinds; report which folder is broken
            raise ValueError(
                f"checkpoint {self.directory / str(step)} is corrupt or unreadable (meta): "
                f"{_reason(e)}"
            ) from e
        return step, dict(out["meta"])

    def restore(
        self, targets: Mapping[str, Any | None], step: int | None = None
    ) -> tuple[dict[str, Any], dict]:
        """Restore the named items of ``step`` (default: the latest).

        Args:
            targets: item name -> a pytree like the saved one (arrays or ShapeDtypeStructs: the
                structure, shapes and dtypes are checked and kept), or None for the raw saved
                tree (nested dicts of arrays).
            step: which step; None = the latest.

        Returns:
            (items, meta): the restored pytrees by name, and the saved meta dict.

        Raises:
            FileNotFoundError: no checkpoint in the folder, or not that step.
            ValueError: a corrupt checkpoint, or a target whose leaves don't match the saved ones.
        """
        step, meta = self.read_meta(step)
        self.verify(step)
        saved = meta.get("items", {})
        for name, target in targets.items():
            if name not in saved:
                raise ValueError(
                    f"checkpoint {self.directory / str(step)} has no item {name!r}; "
                    f"it holds {sorted(saved)}"
                )
            if target is not None:
                want = tree_signature(target)
                if want != saved[name]:
                    diff = [
                        f"{p}: checkpoint {saved[name].get(p, '<missing>')} != expected "
                        f"{want.get(p, '<missing>')}"
                        for p in sorted(set(want) | set(saved[name]))
                        if want.get(p) != saved[name].get(p)
                    ]
                    raise ValueError(
                        f"checkpoint {self.directory / str(step)} item {name!r} does not match "
                        f"the model/optimiser it is restored into ({len(diff)} leaves differ): "
                        + "; ".join(diff[:6])
                    )
        # every leaf restored onto this process's first device: the sharding saved with the
        # checkpoint names the devices that wrote it (a CPU), which another machine lacks
        try:
            args = {
                k: ocp.args.StandardRestore(jax.tree.map(
                    _abstract, self._saved_tree(step, k) if t is None else t))
                for k, t in targets.items()
            }
            out = self._manager.restore(step, args=ocp.args.Composite(**args))
        except Exception as e:
            raise ValueError(
                f"checkpoint {self.directory / str(step)} is corrupt or unreadable: "
                f"{_reason(e)}"
            ) from e
        # orbax returns arrays committed to a device; jit treats those as another signature than
        # freshly created ones and recompiles, so hand back plain (uncommitted) arrays
        return {
            k: jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), out[k]) for k in targets
        }, meta

    def _saved_tree(self, step: int, name: str) -> Any:
        """The saved pytree of item ``name`` at ``step`` as array metadata (shapes, dtypes)."""
        handler = ocp.StandardCheckpointHandler()
        try:
            meta = handler.metadata(self.directory / str(step) / name)
        finally:
            handler.close()  # a failed read leaves no event loop behind for the GC to close
        return getattr(meta, "tree", meta)

    def _complete(self, step: int) -> bool:
        """Whether step folder ``step`` holds a saved checkpoint (its checksums, or for a step
        without them its meta item), not an empty or half-removed folder."""
        d = self.directory / str(step)
        return (d / CHECKSUMS).is_file() or any(p.is_file() for p in (d / "meta").glob("*"))

    def _resolve(self, step: int | None) -> int:
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if step is None:  # the newest step that holds a checkpoint; a newer empty one warns
            good = [s for s in steps if self._complete(s)]
            if not good:
                raise FileNotFoundError(f"no complete checkpoint in {self.directory}: the step "
                                        f"folders {steps} are empty or hold no meta")
            for s in sorted(x for x in steps if x > max(good)):
                warnings.warn(f"checkpoint {self.directory / str(s)} is empty or incomplete; "
                              f"loading step {max(good)}", RuntimeWarning, stacklevel=3)
            return max(good)
        if step not in steps:
            raise FileNotFoundError(
                f"no checkpoint of step {step} in {self.directory}; has {steps}"
            )
        return int(step)


# a run's "kind" in its checkpoints' meta -> (its name in messages, the meta's config key of its
# model: a VAE's VAEConfig, a policy's PolicyTrainConfig)
_KINDS = {"vae": ("VAE", "vae"), "policy": ("policy", "train")}


def open_run(path: str | Path, kind: str,
             step: int | None = None) -> tuple[Checkpointer, int, dict]:
    """The checkpoints of a ``kind`` run ("vae" or "policy") and the meta of one of its steps.

    Args:
        path: a results folder holding checkpoints/, or the checkpoint folder itself.
        kind: the trainer that wrote them (the meta's "kind").
        step: which step; None = the latest.

    Returns:
        (checkpointer, step, meta).

    Raises:
        FileNotFoundError: no checkpoint in the folder, or not that step.
        ValueError: a checkpoint of another kind or without its model's config, or a corrupt one
            (its files differ from their checksums).
    """
    path = Path(path)
    ckpt = Checkpointer(path / "checkpoints" if (path / "checkpoints").is_dir() else path)
    step, meta = ckpt.read_meta(step)
    name, config_key = _KINDS[kind]
    if meta.get("kind") != kind or config_key not in meta.get("config", {}):
        raise ValueError(f"{ckpt.directory}: not a {name} checkpoint (kind={meta.get('kind')!r})")
    ckpt.verify(step)  # before the caller builds its model's shapes to restore into
    return ckpt, step, meta


def _abstract(x: Any) -> jax.ShapeDtypeStruct:
    """The shape and dtype of a leaf, placed on this process's first device."""
    return jax.ShapeDtypeStruct(
        np.shape(x), np.asarray(x).dtype if not hasattr(x, "dtype") else x.dtype,
        sharding=jax.sharding.SingleDeviceSharding(jax.local_devices()[0]),
    )


def _reason(e: BaseException) -> str:
    """An orbax / TensorStore error in a few words: its type and first line, without the
    TensorStore spec (a JSON object of drivers and paths) that its text quotes."""
    text = (str(e).strip().splitlines() or [""])[0]
    text = re.split(r"\s*\[tensorstore_spec|\s*'?\{\\?\"", text, maxsplit=1)[0].rstrip(" :;,")
    if len(text) > 240:  # nested "Error opening ...: " clauses; the cause comes last
        text = "..." + text[-240:]
    return f"{type(e).__name__}: {text}"


def _file_hashes(step_dir: Path) -> dict[str, str]:
    """{relative POSIX path: sha256} of every file in a step folder but the checksums."""
    return {f.relative_to(step_dir).as_posix(): sha256_file(f)
            for f in sorted(step_dir.rglob("*")) if f.is_file() and f.name != CHECKSUMS}


def _disk_full(e: BaseException) -> bool:
    """An error of a write that found no space left (an OSError ENOSPC, or tensorstore's or
    orbax's wrapping of one, which keep only its text)."""
    while e is not None:
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            return True
        if "No space left on device" in str(e):
            return True
        e = e.__cause__ or e.__context__
    return False


def _free_space(path: Path) -> str:
    """The free space of the disk holding ``path`` (or its nearest existing parent), e.g.
    "12.0 MB"."""
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        free = shutil.disk_usage(path).free
    except OSError:
        return "unknown space"
    return f"{free / 1e6:.1f} MB"


class _Held:
    def __init__(self, logger: logging.Logger):
        self.logger, self.records = logger, []

    def filter(self, record: logging.LogRecord) -> bool:
        self.records.append(record)
        return False

    def release(self) -> None:
        """Emit the held records (the save went through: its warnings are worth reading)."""
        for r in self.records:
            self.logger.handle(r)
        self.records = []


@contextlib.contextmanager
def _orbax_log_held() -> Iterator[_Held]:
    """Hold what orbax logs (through absl's logger) during a save: a failing save logs a
    traceback from each of its writers before it raises, the error itself is what to show. The
    caller releases the records once the save went through."""
    logger = logging.getLogger("absl")
    held = _Held(logger)
    logger.addFilter(held.filter)
    try:
        yield held
    finally:
        logger.removeFilter(held.filter)
