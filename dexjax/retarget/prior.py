"""Building the motion prior: sources -> 30 fps -> retarget -> 25-D trajectories -> a cached
PriorDataset (dexjax.data.windows) with its normalisation statistics and a JSON report.

Frames a source marks as missing (NaN keypoints or wrist pose) and frames the retargeter flags
(``nan_frames``) never enter the prior: each sequence is cut into its runs of valid frames. Runs
shorter than the window length N cannot hold a window and are dropped; both are counted in the
report. Frames whose IK did not converge on some finger are kept (the fingertip residual is still
the best reachable one) and counted. The train / val split is drawn per source sequence, so the
runs of one sequence share a split and no window crosses a sequence boundary.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dexjax.configs import to_dict
from dexjax.data.containers import HandMotion, Trajectory
from dexjax.data.coverage import check_joints, coverage_report
from dexjax.data.generator import GeneratorConfig, generate_motions
from dexjax.data.loaders.arctic import load_arctic_processed, load_arctic_raw
from dexjax.data.loaders.dexycb import load_dexycb
from dexjax.data.loaders.grab import load_grab
from dexjax.data.resample import resample_motion
from dexjax.data.windows import PriorDataset, compute_stats, save_prior, split_by_sequence
from dexjax.data.workspace import WorkspaceConfig, place_in_workspace
from dexjax.progress import progress
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.pipeline import retarget_batch

PRIOR_FPS = 30.0
RetargetFn = Callable[[Sequence[HandMotion], RetargetConfig], list[Trajectory]]


@dataclasses.dataclass(frozen=True)
class PriorBuildConfig:
    """Settings of ``build_prior`` (and the flags of `dexjax prior build`).

    Attributes:
        generator: "auto" (the built-in generator when no dataset folder is given), "on", "off".
        gen: the generator's settings.
        seed: seed of the generator and of the train / val split.
        dexycb, arctic, grab: dataset root folders ("" = not used).
        mano_model: path of MANO_RIGHT.pkl (GRAB, and ARCTIC raw_seqs if used).
        arctic_mode: "processed" (splits/*.npy joints) or "raw" (raw_seqs MANO parameters).
        dexycb_camera: camera serial of DexYCB to read ("" = the first one of each sequence).
        chunk_len: N, the window length the prior is for: valid runs shorter than N are dropped.
        val_fraction: fraction of source sequences held out for validation.
        retarget: settings of the retargeter.
        retarget_batch_size: sequences per compiled retargeting batch.
        workspace: where each kept run is placed in the robot's world (dexjax.data.workspace;
            disabled by default: the sources' own frames are kept).
    """

    generator: str = "auto"
    gen: GeneratorConfig = GeneratorConfig()
    seed: int = 0
    dexycb: str = ""
    arctic: str = ""
    grab: str = ""
    mano_model: str = ""
    arctic_mode: str = "processed"
    dexycb_camera: str = ""
    chunk_len: int = 15
    val_fraction: float = 0.1
    retarget: RetargetConfig = RetargetConfig()
    retarget_batch_size: int = 64
    workspace: WorkspaceConfig = WorkspaceConfig()

    def __post_init__(self):
        if self.generator not in ("auto", "on", "off"):
            raise ValueError(f"generator is {self.generator!r}; expected 'auto', 'on' or 'off'")
        if self.arctic_mode not in ("processed", "raw"):
            raise ValueError(f"arctic_mode is {self.arctic_mode!r}; expected 'processed' or 'raw'")
        if self.chunk_len < 1 or self.retarget_batch_size < 1:
            raise ValueError(f"chunk_len = {self.chunk_len}, retarget_batch_size = "
                             f"{self.retarget_batch_size}; expected >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction is {self.val_fraction}; expected in [0, 1)")
        if self.generator == "off" and not (self.dexycb or self.arctic or self.grab):
            raise ValueError("generator is 'off' and no dataset folder is given: no source")

    @property
    def use_generator(self) -> bool:
        return self.generator == "on" or (
            self.generator == "auto" and not (self.dexycb or self.arctic or self.grab))


def load_sources(cfg: PriorBuildConfig) -> dict[str, list[HandMotion]]:
    """Every configured source's motions, at their own fps: {source name: motions}."""
    out: dict[str, list[HandMotion]] = {}
    if cfg.use_generator:
        out["generator"] = generate_motions(cfg.gen, cfg.seed)
    if cfg.dexycb:
        out["dexycb"] = load_dexycb(cfg.dexycb, camera=cfg.dexycb_camera or None)
    if cfg.arctic:
        out["arctic"] = (load_arctic_processed(cfg.arctic) if cfg.arctic_mode == "processed"
                         else load_arctic_raw(cfg.arctic, cfg.mano_model or None))
    if cfg.grab:
        out["grab"] = load_grab(cfg.grab, cfg.mano_model or None)
    return out


def invalid_frames(motion: HandMotion) -> np.ndarray:
    """[T] bool: frames with any non-finite keypoint or wrist pose value."""
    ok = (np.all(np.isfinite(motion.keypoints), axis=(1, 2))
          & np.all(np.isfinite(motion.wrist_pos), axis=1)
          & np.all(np.isfinite(motion.wrist_quat), axis=1))
    return ~ok


def valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[(start, stop)] of the maximal runs of True in valid [T] bool (stop exclusive)."""
    v = np.concatenate([[False], np.asarray(valid, bool), [False]])
    edges = np.flatnonzero(np.diff(v.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def retarget_in_batches(motions: list[HandMotion], cfg: PriorBuildConfig,
                        retarget_fn: RetargetFn | None = None) -> list[Trajectory]:
    """Retarget motions in batches of similar length (fewer padded frames); input order kept.
    Progress in frames per batch goes to stderr (dexjax.progress)."""
    fn = retarget_fn or retarget_batch
    order = np.argsort([m.num_frames for m in motions], kind="stable")
    out: list[Trajectory | None] = [None] * len(motions)
    bs = cfg.retarget_batch_size
    with progress(sum(m.num_frames for m in motions), "prior: retarget", unit="frames") as bar:
        for i in range(0, len(order), bs):
            idx = order[i:i + bs]
            for j, traj in zip(idx, fn([motions[k] for k in idx], cfg.retarget)):
                out[j] = traj
            bar.update(sum(motions[k].num_frames for k in idx))
    return out  # type: ignore[return-value]


def build_prior(cfg: PriorBuildConfig, out_dir: str | Path,
                retarget_fn: RetargetFn | None = None,
                sources: dict[str, list[HandMotion]] | None = None,
                demo_joints: np.ndarray | None = None) -> dict[str, Any]:
    """Build and write the prior (prior.npz + prior.json in out_dir).

    The report's "coverage" entry (dexjax.data.coverage.coverage_report) holds the median and
    p95 nearest-train-frame distance (16 hand joints, rad) of the val frames, and of demo_joints
    when given, with their ratio.

    Args:
        cfg: settings.
        out_dir: output folder.
        retarget_fn: (motions, RetargetConfig) -> Trajectories with extras nan_frames [T] and
            converged [T, 5]; default dexjax.retarget.retarget_batch.
        sources: motions per source name, instead of loading them from cfg (for tests and
            notebooks).
        demo_joints: [T, 16] hand joint angles (rad) of the demos' frames (``actions[:, :16]``
            of the passed demos, concatenated), or None: the coverage then covers the val frames
            only.

    Returns:
        The report written to prior.json.
    """
    t0 = time.time()
    if demo_joints is not None:  # fail before the sources are loaded and retargeted
        demo_joints = check_joints(demo_joints, "demo_joints")
    sources = load_sources(cfg) if sources is None else sources
    n = cfg.chunk_len
    report: dict[str, Any] = {"fps": PRIOR_FPS, "chunk_len": n, "sources": {},
                              "config": to_dict(cfg)}
    motions, origin = [], []
    for name, ms in sources.items():
        report["sources"][name] = {
            "sequences_in": len(ms), "frames_in": int(sum(m.num_frames for m in ms)),
            "fps_in": sorted({float(m.fps) for m in ms})}
        for m in ms:
            motions.append(resample_motion(m, PRIOR_FPS))
            origin.append(name)
    if not motions:
        raise ValueError("no motions from any source; nothing to build")
    split_of_seq = split_by_sequence(len(motions), cfg.val_fraction, cfg.seed)
    trajectories = retarget_in_batches(motions, cfg, retarget_fn)

    pieces, piece_split = [], []
    per_source = {name: {"sequences_30fps": 0, "frames_30fps": 0, "nan_frames": 0,
                         "sequences_shorter_than_N": 0, "runs_shorter_than_N": 0,
                         "frames_in_short_runs": 0, "ik_nonconverged_frames": 0,
                         "runs_kept": 0, "frames_kept": 0} for name in sources}
    short_names = []
    for m, traj, src, split in zip(motions, trajectories, origin, split_of_seq):
        r = per_source[src]
        actions = np.asarray(traj.actions)
        if len(actions) != m.num_frames:
            raise ValueError(f"retargeting {m.meta.get('name')} returned {len(actions)} frames "
                             f"for {m.num_frames}")
        bad = invalid_frames(m) | ~np.all(np.isfinite(actions), axis=1)
        if "nan_frames" in traj.extras:
            bad |= np.asarray(traj.extras["nan_frames"], bool)
        if "converged" in traj.extras:
            nonconv = ~np.all(np.asarray(traj.extras["converged"], bool), axis=1) & ~bad
            r["ik_nonconverged_frames"] += int(nonconv.sum())
        r["sequences_30fps"] += 1
        r["frames_30fps"] += m.num_frames
        r["nan_frames"] += int(bad.sum())
        if m.num_frames < n:
            r["sequences_shorter_than_N"] += 1
            short_names.append(m.meta.get("name", "?"))
        for a, b in valid_runs(~bad):
            if b - a < n:
                r["runs_shorter_than_N"] += 1
                r["frames_in_short_runs"] += b - a
                continue
            pieces.append(actions[a:b].astype(np.float32))
            piece_split.append(split)
            r["runs_kept"] += 1
            r["frames_kept"] += b - a
    for name in sources:
        report["sources"][name].update(per_source[name])
    if not pieces:
        raise ValueError(f"no sequence has a run of >= {n} valid frames; report: {report}")
    pieces = place_in_workspace(pieces, cfg.workspace, cfg.seed)
    lengths = np.array([len(p) for p in pieces])
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    frames = np.concatenate(pieces)
    split = np.asarray(piece_split, np.int8)
    if not np.any(split == 0):
        raise ValueError("every kept sequence fell into the val split; lower val_fraction")
    train_frames = np.concatenate([p for p, s in zip(pieces, split) if s == 0])
    mean, std = compute_stats(train_frames)
    totals = {k: int(sum(r[k] for r in per_source.values())) for k in next(iter(
        per_source.values()))}
    report.update({
        "sequences": int(len(pieces)), "frames": int(len(frames)),
        "train_sequences": int((split == 0).sum()), "val_sequences": int((split == 1).sum()),
        "train_frames": int(lengths[split == 0].sum()),
        "val_frames": int(lengths[split == 1].sum()),
        "nan_frames": totals["nan_frames"],
        "sequences_shorter_than_N": totals["sequences_shorter_than_N"],
        "runs_shorter_than_N": totals["runs_shorter_than_N"],
        "frames_in_short_runs": totals["frames_in_short_runs"],
        "ik_nonconverged_frames": totals["ik_nonconverged_frames"],
        "short_sequence_names": short_names[:100],
    })
    report["coverage"] = coverage_report(PriorDataset(frames, offsets, split, mean, std),
                                         demo_joints, seed=cfg.seed)
    report["build_seconds"] = round(time.time() - t0, 2)
    save_prior(out_dir, frames, offsets, split, mean, std, report)
    return report
