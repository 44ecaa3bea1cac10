"""Learning-rate schedules as multipliers of the peak rate (for ``LambdaLR``).

- ``warmup_stable`` (the paper's): linear warmup from ``min_lr`` to ``lr``, then constant.
- ``cosine`` (VGGT's): the same warmup, then cosine decay to ``min_lr`` at ``total_steps``.
- ``warmup_stable_decay``: warmup, constant, then linear decay to ``min_lr`` over the last
  ``decay_fraction`` of the steps.
"""

from __future__ import annotations

import math

SCHEDULES = ("warmup_stable", "cosine", "warmup_stable_decay")


def lr_multiplier(
    step: int,
    *,
    schedule: str,
    total_steps: int,
    warmup_steps: int,
    lr: float,
    min_lr: float,
    decay_fraction: float = 0.1,
) -> float:
    """Multiplier of ``lr`` at optimiser step ``step`` (0-based)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    floor = min_lr / lr
    if step < warmup_steps:
        return floor + (1 - floor) * step / warmup_steps
    if schedule == "warmup_stable":
        return 1.0
    if schedule == "cosine":
        span = max(1, total_steps - warmup_steps)
        progress = min(1.0, (step - warmup_steps) / span)
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))
    decay_start = total_steps - int(round(decay_fraction * total_steps))
    if step < decay_start:
        return 1.0
    progress = min(1.0, (step - decay_start) / max(1, total_steps - decay_start))
    return 1.0 - (1 - floor) * progress
