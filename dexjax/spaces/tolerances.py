"""Loss weights from task tolerances: what an error in each group of action dimensions costs."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from dexjax.spaces.layout import ACTION_DIM, HAND, WRIST_POS, WRIST_ROT6D


@dataclasses.dataclass(frozen=True)
class Tolerances:
    """What the task tolerates, per group of action dimensions: the scale against which the VAE
    loss and both policy losses weigh their errors.

    Why: the losses work on normalised units (per-dimension std of the data), in which a
    centimetre of wrist position can cost less than a tenth of a radian of one finger joint,
    although the pick-and-place task fails at about 2 cm of wrist error and barely notices
    0.1 rad of PIP. Weighting each normalised dimension by (std / tolerance)^2 makes the loss the
    mean squared error measured in tolerances, the same for every group.

    Attributes:
        joint_rad: rad, a hand-joint error the grasp tolerates.
        wrist_m: m, a wrist-position error per coordinate (the handle leaves ~1-2 cm).
        rot_rad: rad, a wrist-rotation error (rot6d entries move by about the angle).
    """

    joint_rad: float = 0.04
    wrist_m: float = 0.005
    rot_rad: float = math.radians(2.0)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Tolerances.{f.name} is {v!r}; expected a number > 0")

    def per_dim(self) -> jnp.ndarray:
        """[25] the tolerance of each action dimension (rad | m | rot6d units)."""
        return jnp.concatenate([jnp.full(_width(HAND), self.joint_rad),
                                jnp.full(_width(WRIST_POS), self.wrist_m),
                                jnp.full(_width(WRIST_ROT6D), self.rot_rad)]).astype(jnp.float32)


def loss_weights(std: jnp.ndarray, tol: Tolerances | None) -> jnp.ndarray:
    """Weights [25] on normalised squared errors: (std / tolerance)^2, scaled to mean 1 (so the
    loss keeps its overall size and the KL weight keeps its meaning); all ones when ``tol`` is
    None (plain normalised MSE). std: [25], the normalisation std in physical units."""
    if tol is None:
        return jnp.ones(ACTION_DIM, jnp.float32)
    w = (jnp.asarray(std, jnp.float32) / tol.per_dim()) ** 2
    return w / jnp.mean(w)


def _width(s: slice) -> int:
    """The number of entries of a layout slice (dexjax.spaces.layout)."""
    return s.stop - s.start
