"""The learning-rate schedule the trainers share (the VAE's and the policy's cosine)."""

from __future__ import annotations

import optax


def warmup_cosine(peak: float, warmup_steps: int, total_steps: int,
                  end_frac: float) -> optax.Schedule:
    """step -> learning rate: linear from 0 to ``peak`` over ``warmup_steps`` steps, then a
    cosine decay to ``end_frac * peak`` at ``total_steps`` (held after). The update of
    optimiser step s (0-based) uses the value at s.

    Raises:
        ValueError: unless 0 <= warmup_steps < total_steps.
    """
    if not 0 <= warmup_steps < total_steps:
        raise ValueError(f"warmup_steps={warmup_steps} must be in [0, total_steps={total_steps})")
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=peak, warmup_steps=warmup_steps, decay_steps=total_steps,
        end_value=peak * end_frac,
    )
