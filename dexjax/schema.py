"""The one results schema: every table dexjax writes and every column of it, named once here with
its unit and meaning.

A table is ``<run>/tables/<name>.csv`` (dexjax.results); its columns are ``Column`` objects, which
are strings (use them as dict keys, pandas labels, CSV headers) that also carry ``unit`` and
``meaning``. Code that writes or reads a column uses the constant from here, never a literal, so a
name changes in one place.

Units: ``m`` metres, ``mm`` millimetres, ``rad`` radians, ``deg`` degrees, ``s`` seconds,
``nats``, ``x sigma`` (a factor on the paper's observation-noise sigmas: 2 deg joints, 5 mm
positions, 1 deg orientations; dexjax.sim.noise), ``fraction`` (0..1), ``count``, ``bool``, and
``""`` for labels (strings) and indices. The policy diagnostics add ``latent units`` (the VAE's
z), ``x posterior std`` (a latent distance in the frozen encoder's posterior stds), ``mm per unit
z`` and ``mm per posterior std`` (the decoder's wrist sensitivity).

Reading a table written before this schema (``check_columns``): a column under an old name is
renamed through ``RENAMES`` (one entry per old name, with the reason); a column that is neither a
column of the table nor an old name raises ``SchemaError`` naming it. Nothing is guessed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence


class Column(str):
    """A column name (a ``str``) with its unit and meaning."""

    unit: str
    meaning: str

    def __new__(cls, name: str, unit: str, meaning: str) -> Column:
        self = super().__new__(cls, name)
        self.unit, self.meaning = unit, meaning
        return self

    def __getnewargs__(self) -> tuple[str, str, str]:  # pickling keeps unit and meaning
        return (str(self), self.unit, self.meaning)


class SchemaError(ValueError):
    """A table's columns do not match the schema (the message names the column and the table)."""


# ------------------------------------------------------------------ episode rows (evaluate)

CONFIG = Column("config", "", "name of the evaluation condition: the quickstart's final "
                "evaluation and `dexjax evaluate` use the head (or --name); an epoch evaluation "
                "'noise<scale>'; a noise-curve level '<component>/noise=<scale>'")
SEED = Column("seed", "", "the seed of the row: an evaluation's seed in episode tables (episode "
              "keys derive from it; the training seed is train_seed), the training seed in the "
              "VAE sweep")
EPISODE = Column("episode", "", "index of the episode within its evaluation (0, 1, ...)")
FINAL_DIST = Column("final_dist_m", "m", "distance from the cube's final position to the goal; "
                    "NaN for an episode that went NaN. In aggregate tables: the mean over the "
                    "group's episodes that did not go NaN")
SUCCESS = Column("success", "bool", "the episode lifted the cube to within the task's success "
                 "threshold of the goal (False for a NaN episode)")
LIFTED = Column("lifted", "bool", "the cube left the table")
NAN = Column("nan", "bool", "the simulation went NaN; such an episode is counted apart, left out "
             "of every mean of a value (final distance, motion) and a failure in every rate")
NOISE = Column("noise", "x sigma", "observation-noise scale of the evaluation (0: clean)")
BACKEND = Column("backend", "", "simulator: 'mjx' (vmapped, GPUs) or 'c' (C MuJoCo, CPUs)")
REAL_ROBOT = Column("real_robot", "bool", "the commanded actions were fed back as robot state "
                    "(the paper's real robot has no joint encoders)")
HEAD = Column("head", "", "the policy head: 'latent' (predicts z, decoded by the frozen VAE "
              "decoder) or 'direct' (predicts the action chunk)")
POLICY = Column("policy", "", "a trained policy's name in a study of several policy folders: "
                "its head, or '<head>@<folder>' when heads repeat")
EPOCH = Column("epoch", "count", "training epochs done when the row was made (policy "
               "training: the epoch, 1-based)")
TRAIN_SEED = Column("train_seed", "", "the seed the evaluated policy was trained with")
NUM_DEMOS = Column("num_demos", "count", "demonstrations the policy was trained on")
BOUNDARY_STEP = Column("boundary_step_mm", "mm", "mean distance the commanded wrist moves from "
                       "the last executed action of one plan to the first of the next (plan "
                       "boundaries; dexjax.evaluate.rollout.command_steps). In aggregate "
                       "tables: the mean over the group's episodes that did not go NaN")
WITHIN_STEP = Column("within_step_mm", "mm", "mean distance the commanded wrist moves between "
                     "consecutive executed actions of the same plan (as boundary_step_mm)")
MOTION_COLUMNS = (BOUNDARY_STEP, WITHIN_STEP)
"""Per-episode columns of the commanded motion, averaged by an aggregate when every row has them
(rows of older tables do not)."""
METHOD = Column("method", "", "the method word a study ran under (dexjax.presets.METHODS): "
                "'default' (dexjax's pipeline) or 'paper' (every setting the paper states)")
EPOCH_UNIT = Column("epoch_unit", "", "what one training epoch is (PolicyTrainConfig.epoch_unit): "
                    "'windows' (one pass over every window of every demo) or 'act' (one random "
                    "window per demo, as ACT's EpisodicDataset)")
STEPS = Column("steps", "count", "policy optimiser steps done when the row was made")
SAMPLES = Column("samples", "count", "training windows seen when the row was made (steps x batch; "
                 "an 'act' epoch's partial batch counts only its real windows)")
COMPONENT = Column("component", "", "which observations the noise reaches: 'all', 'joint' (hand "
                   "joint angles), 'pos' (wrist and object positions), 'rot' (orientations)")

# ------------------------------------------------------------------ aggregates

EPISODES = Column("episodes", "count", "episodes in the group, NaN ones included")
NAN_EPISODES = Column("nan_episodes", "count", "episodes of the group that went NaN (left out "
                      "of the final-distance and motion means; failures in the rates)")
SUCCESS_RATE = Column("success_rate", "fraction", "successes over ALL the group's episodes: an "
                      "episode that went NaN counts as a failure (dexjax.stats.rate)")
LIFTED_RATE = Column("lifted_rate", "fraction", "lifted episodes over ALL the group's episodes: "
                     "an episode that went NaN counts as a failure (dexjax.stats.rate)")

BOOTSTRAP_INTERVAL = ("95% percentile-bootstrap interval (two-level over training seeds when the "
                      "group holds several: dexjax.stats.seed_bootstrap; else over episodes)")
WILSON_INTERVAL = ("95% Wilson score interval over all the group's episodes, NaN ones as "
                   "failures (dexjax.stats.wilson)")


def interval(col: Column, kind: str = BOOTSTRAP_INTERVAL) -> tuple[Column, Column]:
    """The columns of the interval (``kind``: its description) of an aggregated column:
    ``<col>_lo`` and ``<col>_hi``, in its unit."""
    return tuple(Column(f"{col}_{end}", col.unit, f"{word} bound of the {kind} of {col}")
                 for end, word in (("lo", "lower"), ("hi", "upper")))


FINAL_DIST_LO, FINAL_DIST_HI = interval(FINAL_DIST)
SUCCESS_RATE_LO, SUCCESS_RATE_HI = interval(SUCCESS_RATE, WILSON_INTERVAL)
LIFTED_RATE_LO, LIFTED_RATE_HI = interval(LIFTED_RATE, WILSON_INTERVAL)
AGGREGATED = ((FINAL_DIST, FINAL_DIST), (SUCCESS, SUCCESS_RATE), (LIFTED, LIFTED_RATE))
"""(episode column, its aggregate column) for every column an episode aggregate averages."""

# a group summary of any one column (dexjax.analysis.stats.aggregate; shown, not written)
N = Column("n", "count", "rows averaged (neither NaN nor flagged)")
N_NAN = Column("n_nan", "count", "rows left out: value NaN, infinite or missing, or flagged NaN")
MEAN = Column("mean", "as the value", "mean of the value over the rows averaged")
STD = Column("std", "as the value", "sample standard deviation (ddof 1; NaN for n < 2)")
CI_LO = Column("ci_lo", "as the value", "lower bound of the percentile-bootstrap interval")
CI_HI = Column("ci_hi", "as the value", "upper bound of the percentile-bootstrap interval")

# ------------------------------------------------------------------ training

STEP = Column("step", "count", "optimiser steps done")
LOSS = Column("loss", "normalised", "training objective: per epoch (policy: behaviour-cloning "
              "loss through the decoder) or the mean over the logged block of steps (VAE: "
              "reconstruction + hidden + weighted KL)")
RECON = Column("recon", "normalised", "VAE reconstruction MSE per chunk element")
HIDDEN = Column("hidden", "normalised", "VAE hidden-state reconstruction MSE")
KL = Column("kl", "nats", "KL divergence of the posterior from N(0, I), per chunk")
KL_WEIGHT = Column("kl_weight", "", "the KL term's weight at that step (warm-up)")
GRAD_NORM = Column("grad_norm", "", "global norm of the gradient")
TIME_S = Column("time_s", "s", "seconds since the run (or its resume) started")
VAL_RECON = Column("val_recon", "normalised", "validation reconstruction MSE (z = posterior mean)")
VAL_HIDDEN = Column("val_hidden", "normalised", "validation hidden-state MSE")
VAL_KL = Column("val_kl", "nats", "validation KL per chunk")
VAL_JOINT_RAD = Column("val_joint_rad", "rad", "validation mean |error| over the 16 hand joints")
VAL_WRIST_MM = Column("val_wrist_mm", "mm", "validation mean |error| per wrist coordinate")
VAL_WRIST_DIST_MM = Column("val_wrist_dist_mm", "mm", "validation Euclidean wrist error")
VAL_ROT_DEG = Column("val_rot_deg", "deg", "validation wrist rotation error (geodesic angle)")
VALIDATION = (VAL_RECON, VAL_HIDDEN, VAL_KL, VAL_JOINT_RAD, VAL_WRIST_MM, VAL_WRIST_DIST_MM,
              VAL_ROT_DEG)

# the VAE sweep
LATENT_DIM = Column("latent_dim", "", "latent size D")
CHUNK_LEN = Column("chunk_len", "frames", "chunk length N (30 fps)")
COMPRESSION = Column("compression", "fraction", "D / (N x 25): latent size over chunk size")
TRAIN_WINDOWS = Column("train_windows", "count", "training windows of the prior")
FINAL_TRAIN_LOSS = Column("final_train_loss", "normalised", "mean training loss of the last 10 "
                          "logged blocks")
SEEDS_IN_PROGRAM = Column("seeds_in_program", "count", "seeds trained in the one compiled program")
COMPILE_S = Column("compile_s", "s", "compile time of the program")
TRAIN_S = Column("train_s", "s", "run time of the program (all its seeds)")
TRAIN_S_PER_SEED = Column("train_s_per_seed", "s", "train_s / seeds_in_program")

# ---- policy diagnostics (dexjax.train.policy_diagnostics)
# A trained policy on every window of a set of demos (no dropout, no observation noise): its
# behaviour-cloning error, where the latent head's z lies in the frozen encoder's posterior of the
# target, how far the decoder moves the wrist per unit of z, and how far the plan moves when the
# policy's params move. Physical errors are averaged over windows and chunk frames (padded target
# frames weighed as training weighs them, PolicyTrainConfig.loss_on_padding); they are the same in
# the chunk frame as in the world (one anchor for both chunks). A row holds each per set of demos:
# TRAIN_DIAGNOSTIC[col] / HELDOUT_DIAGNOSTIC[col]; latent-only columns are NaN for the direct head.
NUM_WINDOWS = Column("num_windows", "count", "windows of the set (one per demo frame)")
BC_JOINT_RAD = Column("bc_joint_rad", "rad", "behaviour-cloning error: mean |error| over the 16 "
                      "hand joints of the planned chunk against its target chunk")
BC_WRIST_MM = Column("bc_wrist_mm", "mm", "behaviour-cloning error: mean Euclidean wrist-position "
                     "error of the planned chunk against its target chunk")
BC_ROT_DEG = Column("bc_rot_deg", "deg", "behaviour-cloning error: mean geodesic wrist-rotation "
                    "error of the planned chunk against its target chunk")
BC_LOSS = Column("bc_loss", "normalised", "the behaviour-cloning loss as training computes it "
                 "(tolerance-weighted MSE of normalised chunks; no dropout, no style KL)")
Z_DIST_SIGMA = Column("z_dist_sigma", "x posterior std", "mean over windows of the RMS over latent "
                      "dims of (z - mu) / sigma: the predicted z's distance from the frozen "
                      "encoder's posterior N(mu, sigma^2) of the target chunk (latent head)")
Z_BEYOND_3SIGMA = Column("z_beyond_3sigma", "fraction", "fraction of latent dims (over windows "
                         "and dims) where |z - mu| > 3 sigma (latent head)")
Z_NORM = Column("z_norm", "latent units", "mean ||z|| of the predicted latent (latent head)")
MU_NORM = Column("mu_norm", "latent units", "mean ||mu|| of the encoder's posterior mean of the "
                 "target chunks (latent head)")
POSTERIOR_STD = Column("posterior_std", "latent units", "mean over windows and dims of the "
                       "encoder's posterior std sigma of the target chunks (latent head)")
FLOOR_JOINT_RAD = Column("floor_joint_rad", "rad", "as bc_joint_rad for decode(mu), the encoder "
                         "mean's chunk: the floor a latent head reaching mu would have")
FLOOR_WRIST_MM = Column("floor_wrist_mm", "mm", "as bc_wrist_mm for decode(mu) (latent head)")
FLOOR_ROT_DEG = Column("floor_rot_deg", "deg", "as bc_rot_deg for decode(mu) (latent head)")
FLOOR_LOSS = Column("floor_loss", "normalised", "as bc_loss for decode(mu) (latent head)")
DECODER_MM_PER_Z = Column("decoder_mm_per_z", "mm per unit z", "the decoder's sensitivity at the "
                          "predicted z: mean over windows of the RMS over chunk frames and random "
                          "unit directions u of |d wrist position / dz . u| (= Frobenius norm of "
                          "the frame's [3, D] Jacobian / sqrt(D)) (latent head)")
DECODER_MM_PER_SIGMA = Column("decoder_mm_per_sigma", "mm per posterior std", "as "
                              "decoder_mm_per_z for a step of one mean posterior std in every "
                              "dim (random signs; the Jacobian's columns scaled by the set's mean "
                              "sigma, not divided by sqrt(D)): how far a z_dist_sigma of 1 moves "
                              "the hand to first order (latent head)")
PARAM_SENS_MM = Column("param_sens_mm", "mm", "mean Euclidean move of the executed wrist "
                       "positions of the plan (Algorithm 1's H actions) when the policy's params "
                       "get a relative perturbation params * (1 + param_eps N(0, 1)), mean over "
                       "windows, executed frames and a few draws (the VAE decoder stays frozen)")
PARAM_EPS = Column("param_eps", "fraction", "the relative size of param_sens_mm's perturbation")
POLICY_DIAGNOSTICS = (NUM_WINDOWS, BC_JOINT_RAD, BC_WRIST_MM, BC_ROT_DEG, BC_LOSS, Z_DIST_SIGMA,
                      Z_BEYOND_3SIGMA, Z_NORM, MU_NORM, POSTERIOR_STD, FLOOR_JOINT_RAD,
                      FLOOR_WRIST_MM, FLOOR_ROT_DEG, FLOOR_LOSS, DECODER_MM_PER_Z,
                      DECODER_MM_PER_SIGMA, PARAM_SENS_MM)
"""The diagnostics of one set of demos (the keys of the functions of policy_diagnostics)."""
LATENT_DIAGNOSTICS = (Z_DIST_SIGMA, Z_BEYOND_3SIGMA, Z_NORM, MU_NORM, POSTERIOR_STD,
                      FLOOR_JOINT_RAD, FLOOR_WRIST_MM, FLOOR_ROT_DEG, FLOOR_LOSS,
                      DECODER_MM_PER_Z, DECODER_MM_PER_SIGMA)
"""Those only the latent head has (NaN in a direct head's row)."""


def _per_set(word: str, where: str) -> dict[Column, Column]:
    return {c: Column(f"{word}_{c}", c.unit, f"{c.meaning}; on {where}")
            for c in POLICY_DIAGNOSTICS}


TRAIN_DIAGNOSTIC = _per_set("train", "the demos the policy was trained on")
HELDOUT_DIAGNOSTIC = _per_set("heldout", "held-out demos")
DIAGNOSTIC_COLUMNS = (PARAM_EPS, *TRAIN_DIAGNOSTIC.values(), *HELDOUT_DIAGNOSTIC.values())
"""The columns of a diagnostics row (dexjax.train.policy_diagnostics.diagnostics_row)."""

# retargeting
FRAME = Column("frame", "", "frame index of the sequence")
FINGER = Column("finger", "", "thumb, index, middle, ring or pinky")
RESIDUAL_M = Column("residual_m", "m", "fingertip distance to its (scaled) human target after IK")
CONVERGED = Column("converged", "bool", "the finger's IK met its tolerance")

# added when tables are read (dexjax.analysis.results), never written
RUN = Column("run", "", "the run's folder relative to the opened results folder")

# ------------------------------------------------------------------ kept episodes (rollouts/*.npz)
# The keys of a kept episode's file (dexjax.evaluate.backends.save_rollout) and of the LeRobot
# export's ``dexjax/`` columns. They still carry the names files had before this schema, which
# dexjax/lerobot/ exports: ROLLOUT_POLICY is the row's CONFIG, ROLLOUT_NOISE its NOISE,
# ROLLOUT_FINAL_DIST its FINAL_DIST. To be renamed with dexjax/lerobot/ and its tests.
ROLLOUT_POLICY = Column("policy", "", "the CONFIG of the evaluation the episode belongs to")
ROLLOUT_NOISE = Column("noise_scale", "x sigma", "the NOISE of the evaluation")
ROLLOUT_FINAL_DIST = Column("final_distance_m", "m", "the episode's FINAL_DIST")
FPS = Column("fps", "1/s", "control steps per second")
ROLLOUT_META = (ROLLOUT_POLICY, ROLLOUT_NOISE, SEED, EPISODE, SUCCESS, ROLLOUT_FINAL_DIST, FPS)


# ------------------------------------------------------------------ tables


@dataclasses.dataclass(frozen=True)
class TableSpec:
    """One kind of table: ``tables/<name>.csv``.

    Attributes:
        name: the file stem.
        meaning: one line: what one row is.
        columns: every column it may hold, in writing order.
        per_condition: columns that appear once per evaluation condition, as
            ``<condition>/<column>`` (``condition_column``).
    """

    name: str
    meaning: str
    columns: tuple[Column, ...]
    per_condition: tuple[Column, ...] = ()

    def __post_init__(self):
        names = [*self.columns, *self.per_condition]
        if len(set(names)) != len(names):
            raise ValueError(f"schema table {self.name!r} names a column twice: {names}")

    def column(self, name: str) -> Column:
        """The Column called ``name`` (``<condition>/<column>``: the per-condition one).
        SchemaError naming it and the table's columns when there is none."""
        for c in self.columns:
            if c == name:
                return c
        condition, _, base = name.rpartition("/")
        for c in self.per_condition if condition else ():
            if c == base:
                return condition_column(condition, c)
        per = (f", and <condition>/ of {list(self.per_condition)}" if self.per_condition else "")
        raise SchemaError(f"table {self.name!r} has no column {name!r}; its columns: "
                          f"{list(self.columns)}{per}")


EPISODE_COLUMNS = (CONFIG, SEED, EPISODE, FINAL_DIST, SUCCESS, LIFTED, NAN)
"""The columns of every episode row (dexjax.evaluate.metrics.episode_rows), in order; then the
MOTION_COLUMNS where the simulator run gave them (every closed-loop evaluation does)."""
CONDITION_COLUMNS = (NOISE, BACKEND, REAL_ROBOT, HEAD, POLICY, EPOCH, TRAIN_SEED, NUM_DEMOS,
                     COMPONENT, METHOD, EPOCH_UNIT, STEPS, SAMPLES)
"""The columns that say which condition an episode ran in (added per evaluation or study)."""
AGGREGATE_COLUMNS = (EPISODES, NAN_EPISODES, FINAL_DIST, FINAL_DIST_LO, FINAL_DIST_HI,
                     SUCCESS_RATE, SUCCESS_RATE_LO, SUCCESS_RATE_HI, LIFTED_RATE, LIFTED_RATE_LO,
                     LIFTED_RATE_HI)
"""The columns of an episode aggregate after its group keys (dexjax.evaluate.metrics.aggregate);
then the MOTION_COLUMNS' means where the rows have them."""

EPISODES_TABLE = TableSpec(
    "episodes", "one closed-loop episode (evaluate, the quickstart's eval/ and policy runs, every "
    "study)", EPISODE_COLUMNS + MOTION_COLUMNS + CONDITION_COLUMNS)
AGGREGATE_TABLE = TableSpec(
    "aggregate", "one group of episodes (its condition columns), means and rates with 95% "
    "intervals", (CONFIG, *CONDITION_COLUMNS, *AGGREGATE_COLUMNS, *MOTION_COLUMNS))
CURVES_TABLE = TableSpec(
    "curves", "one noise level of one policy's robustness curve (experiments/noise_curves.py)",
    (POLICY, HEAD, COMPONENT, NOISE, *AGGREGATE_COLUMNS, *MOTION_COLUMNS))
POLICY_LOSS_TABLE = TableSpec("policy_loss", "one behaviour-cloning epoch",
                              (EPOCH, LOSS, STEPS, SAMPLES))
POLICY_EVALS_TABLE = TableSpec(
    "policy_evals", "one evaluation during policy training (aggregates per condition)", (EPOCH,),
    per_condition=(FINAL_DIST, SUCCESS_RATE, NAN_EPISODES))
VAE_METRICS_TABLE = TableSpec(
    "metrics", "one logged block of VAE training steps (validation columns on evaluation steps "
    "only)", (STEP, LOSS, RECON, HIDDEN, KL, KL_WEIGHT, GRAD_NORM, TIME_S, *VALIDATION))
SWEEP_TABLE = TableSpec(
    "sweep", "one (D, N, seed) of the VAE sweep (experiments/vae_sweep.py)",
    (LATENT_DIM, CHUNK_LEN, SEED, COMPRESSION, TRAIN_WINDOWS, *VALIDATION, FINAL_TRAIN_LOSS,
     SEEDS_IN_PROGRAM, COMPILE_S, TRAIN_S, TRAIN_S_PER_SEED))
DIAGNOSTICS_TABLE = TableSpec(
    "diagnostics", "one evaluated epoch of one training seed of a study policy "
    "(dexjax.train.policy_diagnostics; dexjax.study.Diagnosed)",
    (METHOD, HEAD, NUM_DEMOS, TRAIN_SEED, EPOCH, EPOCH_UNIT, STEPS, SAMPLES, *DIAGNOSTIC_COLUMNS))
REAL_SEQUENCE_TABLE = TableSpec(
    "real_sequence", "one finger of one frame of the retargeted real sequence",
    (FRAME, FINGER, RESIDUAL_M, CONVERGED))

TABLES: dict[str, TableSpec] = {t.name: t for t in (
    EPISODES_TABLE, AGGREGATE_TABLE, CURVES_TABLE, POLICY_LOSS_TABLE, POLICY_EVALS_TABLE,
    VAE_METRICS_TABLE, SWEEP_TABLE, DIAGNOSTICS_TABLE, REAL_SEQUENCE_TABLE)}
"""Every table dexjax writes, by file stem."""

RENAMES: dict[str, dict[str, Column]] = {
    # Other names of today's columns, per table: dexjax's evaluation never wrote them in these
    # tables (`git log -S`), but the notebooks before this schema accepted them (guessing between
    # names) and kept-episode files use them (ROLLOUT_*), so a table made by hand or by another
    # tool with them is read with the column renamed. `config` is not renamed to `head`: it held
    # the head only in some runs (the quickstart's eval/), so an old table without `head` is read
    # as it is, and code that needs `head` names the missing column.
    name: {"final_distance_m": FINAL_DIST, "final_dist": FINAL_DIST, "noise_scale": NOISE}
    for name in (EPISODES_TABLE.name, AGGREGATE_TABLE.name)
}


def condition_column(condition: str, col: Column) -> Column:
    """The column ``<condition>/<col>`` of a per-condition table (policy_evals), e.g.
    ``noise1/final_dist_m``."""
    return Column(f"{condition}/{col}", col.unit, f"{col.meaning} (condition {condition})")


def check_columns(table: str, columns: Iterable[str], where: str = "") -> dict[str, Column]:
    """The renames that bring a table's columns to the schema's names.

    Args:
        table: the table's name (file stem); a table the schema does not name is not checked.
        columns: its columns as read.
        where: the file, for the message.

    Returns:
        {old name: new Column} for each column under an old name (``RENAMES``); {} when every
        column is the schema's.

    Raises:
        SchemaError: a column is neither the table's nor an old name of one (naming it), or an
            old name and its new name are both present.
    """
    spec = TABLES.get(table)
    if spec is None:
        return {}
    columns = list(columns)
    renames = {c: RENAMES.get(table, {})[c] for c in columns if c in RENAMES.get(table, {})}
    for old, new in renames.items():
        if new in columns:
            raise SchemaError(f"table {table!r}{where and f' ({where})'} holds both {old!r} and "
                              f"{new!r} (its new name); expected one")
    for c in columns:
        if c not in renames:
            try:
                spec.column(c)
            except SchemaError as e:
                raise SchemaError(f"{e}{where and f' (in {where})'}") from None
    return renames


def check_written(table: str, columns: Iterable[str], where: str = "") -> None:
    """SchemaError naming the column when a table of the schema is about to be written with a
    column that is not one of its own (an old name included: ``RENAMES`` is for reading only)."""
    columns = list(columns)
    old = check_columns(table, columns, where)
    if old:
        first = next(iter(old))
        raise SchemaError(f"table {table!r}{where and f' ({where})'}: column {first!r} is an old "
                          f"name; write it as {old[first]!r}")


def describe(table: str | TableSpec) -> list[dict[str, str]]:
    """One dict per column of a table: column, unit, meaning (for docs and notebooks)."""
    spec = TABLES[table] if isinstance(table, str) else table
    return [{"column": str(c), "unit": c.unit, "meaning": c.meaning}
            for c in (*spec.columns, *spec.per_condition)]


def require(columns: Sequence[str], *wanted: str, where: str = "a table") -> None:
    """KeyError naming the missing columns, ``where`` they were looked for and the columns there
    are, when any of ``wanted`` is not among ``columns``."""
    missing = [w for w in wanted if w not in columns]
    if missing:
        raise KeyError(f"{where} has no column(s) {missing}; it has {list(columns)}")


