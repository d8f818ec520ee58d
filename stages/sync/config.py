"""Settings of the sync stage, in a module of their own so that reading or building them imports neither
torch nor syncmatch (:meth:`SyncStageConfig.robust` imports syncmatch when called)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import syncmatch

#: ``syncmatch.BRIDGE_STEPS``, repeated here so that checking a config does not import syncmatch (a test
#: checks that the two agree).
BRIDGE_STEPS = ("identity", "constant_velocity")


@dataclass
class SyncStageConfig:
    """Settings of the sync stage; ``gart_schedule`` lists lambda (per metre) per GART step, () disables."""

    rotation_scale_deg: float = 2.0
    translation_scale_m: float = 0.05
    max_iterations: int = 10
    drop_factor: float = 4.0
    # Pairs at most this many frames apart are trusted first (checked on short cycles); longer ones must
    # agree with them. Frames are in time order; all-pairs sequences would otherwise trust pairs half a
    # sequence apart, where repeated structure (identical walls) gives consistent wrong registrations.
    short_span: int | None = 4
    # Longer pairs are used only when they agree with the solution of the short ones this well (generous:
    # it catches registrations of the wrong place, not drift).
    long_max_rotation_deg: float = 10.0
    long_max_translation_m: float = 0.3
    # A pair its depth maps verify (below) is exempt from that gate, which drift of the short pairs' solution
    # can exceed on long sequences, but not from this rotation bound: a room's corners and repeated walls
    # agree in depth under a quarter turn too (sparse_easy: 0.48-1.0 of a wrong pair's depth pixels agree,
    # 0.85 median). No translation bound: the short pairs of a 1,000-frame long_loop drift by more than 1 m.
    verified_max_rotation_deg: float = 30.0
    # Longer pairs are checked against their depth maps (stages.sync.depth_witness): rejected when fewer than
    # this share of depth pixels agree (within depth_check_tolerance * depth + depth_check_floor_m) under
    # the pair's transform, verified (trusted from the first solve, exempt from the gate above) otherwise.
    # The share needed is lowered to depth_check_margin below the short pairs' median agreement where that
    # is lower (a noisy sensor). 0 disables the check.
    depth_check_min_agreement: float = 0.9
    depth_check_margin: float = 0.05
    depth_check_tolerance: float = 0.06
    depth_check_floor_m: float = 0.02
    depth_check_samples: int = 1500
    gart_schedule: tuple[float, ...] = (10.0,)
    loop_per_frame: int = 1
    loop_min_gap: int = 30
    loop_max_distance_m: float = 0.75
    loop_max_angle_deg: float = 35.0
    loop_min_frames: int = 101  # pose-based loops only for sequences longer than this (shorter: all pairs)
    min_overlap: float = 0.2  # GART and pose loops only match pairs the poses say overlap at least this much
    # How a separately solved component is placed across its bridge: "constant_velocity" continues the
    # registered neighbour's last step over the gap (at most bridge_velocity_frames frames), "identity"
    # puts the bridge frame where its neighbour is.
    bridge_step: str = "constant_velocity"
    bridge_velocity_frames: int = 10
    min_pairs: int = 2  # the k of the quality share "frames with >= k accepted pairs"

    def __post_init__(self) -> None:
        self.gart_schedule = tuple(float(v) for v in self.gart_schedule)
        if self.bridge_step not in BRIDGE_STEPS:
            raise ValueError(f"sync: bridge_step must be one of {BRIDGE_STEPS}, got {self.bridge_step!r}")
        if not 0.0 <= self.depth_check_min_agreement <= 1.0:
            raise ValueError(f"sync: depth_check_min_agreement must be in [0, 1], got {self.depth_check_min_agreement}")
        if not 0.0 <= self.depth_check_margin < 1.0:
            raise ValueError(f"sync: depth_check_margin must be in [0, 1), got {self.depth_check_margin}")
        if self.depth_check_tolerance <= 0 or self.depth_check_floor_m < 0 or self.depth_check_samples < 50:
            raise ValueError("sync: depth_check_tolerance must be > 0, depth_check_floor_m >= 0 and "
                             f"depth_check_samples >= 50, got {self.depth_check_tolerance}, "
                             f"{self.depth_check_floor_m}, {self.depth_check_samples}")
        if self.verified_max_rotation_deg < self.long_max_rotation_deg:
            raise ValueError("sync: verified_max_rotation_deg must be at least long_max_rotation_deg, got "
                             f"{self.verified_max_rotation_deg} < {self.long_max_rotation_deg}")
        if self.bridge_velocity_frames < 0:
            raise ValueError(f"sync: bridge_velocity_frames must be >= 0, got {self.bridge_velocity_frames}")

    def robust(self) -> syncmatch.RobustSyncConfig:
        import syncmatch

        return syncmatch.RobustSyncConfig(rotation_scale_deg=self.rotation_scale_deg, translation_scale_m=self.translation_scale_m,
                                max_iterations=self.max_iterations, drop_factor=self.drop_factor)
