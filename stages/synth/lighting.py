"""Light intensity over time: steady, slow dimming swings, or lights switching off and on."""

from __future__ import annotations

import numpy as np

from .config import SceneConfig

LIGHT_CHANGES = ("none", "dim", "switch", "both")
SWITCH_RAMP_S = 0.15


class LightSchedule:
    """Per-light intensity multipliers as a function of time (seconds from the first frame).

    ``dim``: each light swings slowly (period 3-8 s) down to ``1 - amount``; ``switch``: about one
    event per 4 s where one light drops to ``1 - amount`` for 0.5-2.5 s with short ramps; ``both``.
    """

    def __init__(self, config: SceneConfig, num_lights: int, duration_s: float, rng: np.random.Generator) -> None:
        if config.light_change not in LIGHT_CHANGES:
            raise ValueError(f"unknown light_change {config.light_change!r}; expected one of {LIGHT_CHANGES}")
        self.mode = config.light_change
        self.amount = float(np.clip(config.light_change_amount, 0.0, 1.0))
        self.num_lights = num_lights
        self.periods = rng.uniform(3.0, 8.0, size=num_lights)
        self.phases = rng.uniform(0, 2 * np.pi, size=num_lights)
        events = max(1, int(round(duration_s / 4.0)))
        self.events = [
            (int(rng.integers(num_lights)), float(rng.uniform(0.1, 0.8) * duration_s), float(rng.uniform(0.5, 2.5)))
            for _ in range(events)
        ]

    def __call__(self, t: float) -> np.ndarray:
        """[L] intensity multipliers at time t."""
        scale = np.ones(self.num_lights)
        if self.mode in ("dim", "both") and self.amount > 0:
            scale *= 1.0 - self.amount * 0.5 * (1.0 - np.cos(2 * np.pi * t / self.periods + self.phases))
        if self.mode in ("switch", "both") and self.amount > 0:
            for light, start, length in self.events:
                ramp_in = np.clip((t - start) / SWITCH_RAMP_S, 0.0, 1.0)
                ramp_out = np.clip((start + length - t) / SWITCH_RAMP_S, 0.0, 1.0)
                scale[light] *= 1.0 - self.amount * min(ramp_in, ramp_out)
        return scale
