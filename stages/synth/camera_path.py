"""Hand-held camera trajectories: a smooth loop around the room, looking across it.

The camera goes round an ellipse centred near the room centre (radius = speed / turn rate, limited so
it stays about a metre from the walls), looking at a point beyond the centre, so it sees furniture
and the far walls with parallax and comes back to places it has seen once it completes a loop. On top:
speed variation, slow wobble of position, height, look-at point and roll (sums of a few sinusoids
with random frequencies and phases), and hand shake (the same at several hertz). Everything is a
closed-form function of time, so poses can be evaluated at any instant (motion blur, ground truth).

World frame: z up, the floor at z = 0. Poses are ``world_from_cam`` with OpenCV camera axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import TrajectoryConfig

WALL_CLEARANCE_M = 1.05  # the orbit keeps this far (plus wobble) from every wall
MIN_RADIUS_M = 0.3
LOOK_BEYOND_M = 1.0  # the camera looks at a point this far past the orbit centre
LOOK_HEIGHT_M = 0.85


@dataclass(frozen=True)
class _Sines:
    """A sum of sinusoids per output dimension: amplitude [K x D], frequency [K x D] Hz, phase [K x D]."""

    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, dims: int, amplitude: float, f_lo: float, f_hi: float, terms: int = 3) -> "_Sines":
        freq = rng.uniform(f_lo, f_hi, size=(terms, dims))
        phase = rng.uniform(0, 2 * np.pi, size=(terms, dims))
        weights = rng.uniform(0.5, 1.0, size=(terms, dims))
        weights *= np.sqrt(2.0 / (weights**2).sum(axis=0, keepdims=True))  # the signal's RMS is `amplitude`
        return cls(amplitude * weights, freq, phase)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """t: [N] seconds -> [N x D]."""
        arg = 2 * np.pi * self.frequency[None] * t[:, None, None] + self.phase[None]
        return (self.amplitude[None] * np.sin(arg)).sum(axis=1)


def _small_rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation vectors [N x 3] (radians) -> [N x 3 x 3] (Rodrigues)."""
    theta = np.linalg.norm(angles, axis=1)
    k = angles / np.maximum(theta, 1e-12)[:, None]
    K = np.zeros((len(angles), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def look_at(positions: np.ndarray, targets: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """World rotations [N x 3 x 3] of OpenCV cameras at ``positions`` [N x 3] looking at ``targets`` [N x 3].

    Columns are the camera x (right), y (down) and z (forward) axes in world coordinates.
    """
    forward = targets - positions
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, up[None])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=2)


class CameraPath:
    """A deterministic hand-held trajectory inside a room.

    Args:
        room_half_xy: (hx, hy) half extents of the room floor (the room spans [-hx, hx] x [-hy, hy]).
        duration_s: length of the sequence (for ``config.loops``).
        rng: randomness for the loop shape, phases and frequencies.
    """

    def __init__(self, config: TrajectoryConfig, room_half_xy: tuple[float, float], duration_s: float, rng: np.random.Generator) -> None:
        self.config = config
        hx, hy = room_half_xy
        if config.loops is not None:
            omega = 2 * np.pi * config.loops / max(duration_s, 1e-3)
        else:
            omega = np.deg2rad(config.turn_rate_dps)
        radius = config.speed_mps / max(omega, 1e-6)
        self.omega = float(omega)
        self.centre = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15)])
        self._shape = (float(rng.uniform(0.0, 0.12)), float(rng.uniform(0, 2 * np.pi)))
        # The bulging ellipse (radius * (1 + bulge)) around the offset centre keeps clear of the walls.
        reach = 1.0 + self._shape[0]
        self.radii = (
            float(np.clip(radius, MIN_RADIUS_M, max((hx - WALL_CLEARANCE_M - abs(self.centre[0])) / reach, MIN_RADIUS_M))),
            float(np.clip(radius, MIN_RADIUS_M, max((hy - WALL_CLEARANCE_M - abs(self.centre[1])) / reach, MIN_RADIUS_M))),
        )
        self.direction = float(rng.choice([-1.0, 1.0]))
        self.theta0 = float(rng.uniform(0, 2 * np.pi))
        f_speed = float(rng.uniform(0.05, 0.15))
        if config.loops is not None:
            # A whole number of speed cycles over the sequence, so a whole number of loops closes exactly.
            f_speed = max(1.0, round(f_speed * duration_s)) / max(duration_s, 1e-3)
        self._speed_wave = (config.speed_variation * omega / (2 * np.pi * f_speed), f_speed, float(rng.uniform(0, 2 * np.pi)))
        self._wobble = _Sines.random(rng, 3, config.wobble_m, 0.08, 0.4)
        self._look = _Sines.random(rng, 3, config.look_wobble_m, 0.05, 0.3)
        self._roll = _Sines.random(rng, 1, np.deg2rad(config.roll_deg), 0.05, 0.3)
        self._shake_rot = _Sines.random(rng, 3, np.deg2rad(config.shake_deg), 0.6 * config.shake_hz, 1.6 * config.shake_hz, terms=4)
        self._shake_pos = _Sines.random(rng, 3, config.shake_m, 0.6 * config.shake_hz, 1.6 * config.shake_hz, terms=4)

    def angle(self, t: np.ndarray) -> np.ndarray:
        """Loop angle [N] (radians) at times t [N] (seconds from the first frame)."""
        amp, f, phi = self._speed_wave
        return self.theta0 + self.direction * (self.omega * t + amp * (np.sin(2 * np.pi * f * t + phi) - np.sin(phi)))

    def positions(self, t: np.ndarray) -> np.ndarray:
        """Camera centres [N x 3] at times t [N] (without hand shake)."""
        t = np.asarray(t, dtype=np.float64)
        theta = self.angle(t)
        bulge = 1.0 + self._shape[0] * np.sin(2 * theta + self._shape[1])
        xy = self.centre[None] + np.stack([self.radii[0] * np.cos(theta), self.radii[1] * np.sin(theta)], 1) * bulge[:, None]
        wobble = self._wobble(t)
        z = self.config.height_m + wobble[:, 2]
        return np.concatenate([xy + wobble[:, :2], z[:, None]], axis=1)

    def world_from_cam(self, t: np.ndarray) -> np.ndarray:
        """Poses [N x 4 x 4] (world_from_cam, OpenCV axes) at times t [N] seconds from the first frame."""
        t = np.asarray(t, dtype=np.float64)
        theta = self.angle(t)
        pos = self.positions(t)
        outward = np.stack([np.cos(theta), np.sin(theta)], 1)
        target_xy = self.centre[None] - LOOK_BEYOND_M * outward
        target = np.concatenate([target_xy, np.full((len(t), 1), LOOK_HEIGHT_M)], 1) + self._look(t)
        R = look_at(pos, target)
        roll = np.zeros((len(t), 3))
        roll[:, 2] = self._roll(t)[:, 0]
        R = R @ _small_rotation(roll) @ _small_rotation(self._shake_rot(t))
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, :3, :3] = R
        out[:, :3, 3] = pos + self._shake_pos(t)
        return out
