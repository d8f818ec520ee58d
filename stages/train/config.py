"""Settings of self-supervised training (``syncpose train``) and of the per-run fine-tuning stage."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


def _check_pair(name: str, value: tuple[int, int]) -> tuple[int, int]:
    pair = tuple(int(v) for v in value)
    if len(pair) != 2:
        raise ValueError(f"{name} must be two integers, got {value!r}")
    return pair  # type: ignore[return-value]


@dataclass
class TrainConfig:
    """One training run: clips of ``views`` RGB-D frames, the multiview registration loss, AdamW.

    resolution: (height, width) the clips are resized to (multiples of 4; intrinsics scaled to match).
    views: frames per clip (the paper's best: 5). spacing: (min, max) frames between consecutive views of a
    clip, drawn uniformly per clip (wider baselines with a larger max). batch: clips per optimizer step.
    lr / weight_decay: AdamW (the paper's 1e-3 / 1e-3); warmup_steps: linear warm-up (None = 5% of the
    steps), then cosine decay to ``final_lr_ratio * lr``; grad_clip: max gradient norm (0 = off).
    hypotheses: WP-RANSAC subsets per pair in training (the reference: 128). confidence_threshold: g of the
    non-adjacent pair confidences. gart_schedule: lambda per refinement step (the paper's 10; () = none).
    checkpoint_every: steps between resumable checkpoints (also written at the end).
    holdout_fraction: the last part of every sequence long enough for it is never sampled for training;
    ``eval_clips`` clips from it are registered every ``eval_every`` steps (and at the start and the end):
    their loss, and, if ``eval_ground_truth`` and the frames have ground truth, the rotation / translation
    error of the synchronized poses (evaluation only: ground truth never enters the loss).
    device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``; threads: torch CPU threads (None = leave).
    cache_frames: decoded, resized frames kept in memory (0 = none).
    """

    steps: int = 300
    resolution: tuple[int, int] = (120, 160)
    views: int = 5
    spacing: tuple[int, int] = (1, 8)
    batch: int = 2
    lr: float = 1e-3
    weight_decay: float = 1e-3
    warmup_steps: int | None = None
    final_lr_ratio: float = 0.01
    grad_clip: float = 1.0
    hypotheses: int = 128
    confidence_threshold: float = 0.4
    gart_schedule: tuple[float, ...] = (10.0,)
    checkpoint_every: int = 25
    log_every: int = 10
    eval_every: int = 50
    eval_clips: int = 8
    eval_ground_truth: bool = True
    holdout_fraction: float = 0.15
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    cache_frames: int = 512

    def __post_init__(self) -> None:
        self.resolution = _check_pair("resolution", self.resolution)
        self.spacing = _check_pair("spacing", self.spacing)
        self.gart_schedule = tuple(float(v) for v in self.gart_schedule)
        h, w = self.resolution
        if h < 8 or w < 8 or h % 4 or w % 4:
            raise ValueError(f"resolution must be at least 8x8 and a multiple of 4 (the backbone's stride), got {h}x{w}")
        if self.steps < 1 or self.batch < 1 or self.views < 2:
            raise ValueError(f"need steps >= 1, batch >= 1 and views >= 2, got {self.steps}, {self.batch}, {self.views}")
        if not 1 <= self.spacing[0] <= self.spacing[1]:
            raise ValueError(f"spacing must be 1 <= min <= max, got {self.spacing}")
        if self.checkpoint_every < 1 or self.eval_every < 1 or self.log_every < 1:
            raise ValueError("checkpoint_every, eval_every and log_every must be >= 1")
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("need lr > 0, weight_decay >= 0 and grad_clip >= 0")

    @property
    def warmup(self) -> int:
        return self.warmup_steps if self.warmup_steps is not None else max(1, round(0.05 * self.steps))

    def identity(self) -> dict:
        """The settings a resumed run must share with the run it continues (not logging or evaluation)."""
        skip = {"checkpoint_every", "log_every", "device", "threads", "cache_frames"}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items() if k not in skip}


@dataclass
class FinetuneConfig:
    """The finetune stage: adapt the features to the run's own sequences (no ground truth read).

    steps: optimizer steps on CPU; cuda_steps: on a CUDA device. The rest as in :class:`TrainConfig`;
    a smaller learning rate than from-scratch training, since it starts from a trained checkpoint.
    """

    steps: int = 200
    cuda_steps: int = 2000
    resolution: tuple[int, int] = (120, 160)
    views: int = 5
    spacing: tuple[int, int] = (1, 6)
    batch: int = 2
    lr: float = 2e-4
    weight_decay: float = 1e-3
    warmup_steps: int = 10
    grad_clip: float = 1.0
    checkpoint_every: int = 25
    eval_every: int = 50
    eval_clips: int = 4
    holdout_fraction: float = 0.1
    device: str = "auto"

    def __post_init__(self) -> None:
        self.resolution = _check_pair("resolution", self.resolution)
        self.spacing = _check_pair("spacing", self.spacing)
        self.train_config(False, 0)  # validates the rest

    def train_config(self, on_cuda: bool, seed: int) -> TrainConfig:
        """The training settings this stage runs with on the chosen device."""
        steps = self.cuda_steps if on_cuda else self.steps
        return TrainConfig(
            steps=steps, resolution=self.resolution, views=self.views, spacing=self.spacing, batch=self.batch,
            lr=self.lr, weight_decay=self.weight_decay, warmup_steps=min(self.warmup_steps, steps),
            grad_clip=self.grad_clip, checkpoint_every=self.checkpoint_every, eval_every=self.eval_every,
            eval_clips=self.eval_clips, eval_ground_truth=False, holdout_fraction=self.holdout_fraction,
            seed=seed, device=self.device,
        )


@dataclass
class KeypointFinetuneConfig:
    """The keypoint path's finetune stage (``estimate.keypoint_finetune``).

    enabled: run it (``--no-finetune`` turns it off for one command). Model: ``hidden`` units of the
    residual MLP. Correspondences: frame pairs ``gaps`` apart (at most ``max_frame_pairs`` per sequence),
    a keypoint of j is a positive of one of i within ``pixel_tol`` px and ``depth_tol`` (relative) depth,
    pairs with fewer than ``min_positives`` are dropped, at most ``max_positives_per_pair`` kept.
    Training: ``steps_per_frame`` AdamW steps per frame of the dataset (at least ``min_steps``, at most
    ``steps``) of ``batch`` positives from ``pairs_per_batch`` frame pairs, triplet ``margin``: a budget
    from the data, so the checkpoint is the same on any machine. Time is a cap on top: ``budget_s`` seconds,
    or when None ``budget_share`` of the pass-0 estimator's run time on the dataset (at least
    ``min_budget_s``); it binds only where training runs far slower than the estimator, and says so. Model selection: every ``validation_every``-th
    training frame pair is kept for validation (at most ``max_validation_pairs``, evenly spread: a score
    matches every one of them); every ``eval_every`` steps the model is scored by its
    correct ratio-test (``ratio``) mutual matches there, and the best one (the untrained one included:
    RootSIFT wins ties, and against any model that gains less than ``min_validation_gain`` over it) is the
    checkpoint. Held aside: every ``holdout_every``-th frame;
    up to ``holdout_pairs`` pairs of them ``holdout_gaps`` apart are registered with and without the model.
    """

    enabled: bool = True
    hidden: int = 256
    gaps: tuple[int, ...] = (1, 2, 3, 5, 8, 12, 16, 24)
    max_frame_pairs: int = 400
    pixel_tol: float = 2.5
    depth_tol: float = 0.03
    min_positives: int = 15
    max_positives_per_pair: int = 256
    steps: int = 2000  # the suite's 1,140 frames reach it; 400 steps gained 1% on validation there, 2000 2.5%
    steps_per_frame: float = 2.0
    min_steps: int = 100
    batch: int = 512
    pairs_per_batch: int = 4
    lr: float = 3e-3
    weight_decay: float = 1e-4
    margin: float = 1.0
    loss: str = "infonce"  # or "triplet" (HardNet-style; it collapsed to loss = margin in a 48-frame run)
    temperature: float = 0.05
    negative_radius_m: float = 0.05
    checkpoint_every: int = 100
    validation_every: int = 6
    max_validation_pairs: int = 48
    min_validation_gain: float = 0.01  # below it pass 1 would only repeat pass 0: skipped
    eval_every: int = 50
    ratio: float = 0.85
    budget_s: float | None = None
    budget_share: float = 0.25  # a cap on training; positives and the held-aside check come on top
    min_budget_s: float = 5.0
    holdout_every: int = 4
    holdout_gaps: tuple[int, ...] = (8, 12, 16)
    holdout_pairs: int = 24
    threads: int | None = 1  # a tiny model: more threads only add synchronisation cost

    def __post_init__(self) -> None:
        self.gaps = tuple(int(g) for g in self.gaps)
        self.holdout_gaps = tuple(int(g) for g in self.holdout_gaps)
        if self.steps < 1 or self.batch < 2 or self.pairs_per_batch < 1 or self.hidden < 1:
            raise ValueError("keypoint_finetune needs steps >= 1, batch >= 2, pairs_per_batch >= 1 and hidden >= 1")
        if self.max_validation_pairs < 1:
            raise ValueError("keypoint_finetune.max_validation_pairs must be >= 1")
        if self.steps_per_frame <= 0 or self.min_steps < 1:
            raise ValueError("keypoint_finetune needs steps_per_frame > 0 and min_steps >= 1")
        if not 0.0 < self.budget_share <= 1.0:
            raise ValueError(f"keypoint_finetune.budget_share must be in (0, 1], got {self.budget_share}")
        if self.checkpoint_every < 1:
            raise ValueError("keypoint_finetune.checkpoint_every must be >= 1")
        if self.loss not in ("triplet", "infonce"):
            raise ValueError(f"keypoint_finetune.loss must be 'triplet' or 'infonce', got {self.loss!r}")

    def step_budget(self, frames: int) -> int:
        """Training steps for a dataset of ``frames`` frames: ``steps_per_frame`` each, within [min_steps, steps]."""
        return int(min(self.steps, max(self.min_steps, round(self.steps_per_frame * frames))))

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the run it continues (not the budget or the bookkeeping)."""
        skip = {"enabled", "checkpoint_every", "budget_s", "budget_share", "min_budget_s", "threads", "holdout_pairs"}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items() if k not in skip}
