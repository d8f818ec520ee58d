"""The training loop: seeded clips -> MultiviewModel loss -> AdamW with warm-up and cosine decay.

Reproducible and resumable: the clips and the WP-RANSAC draws of step k come from generators seeded by
(seed, k), so they do not depend on what ran before; model, optimizer, scheduler, torch RNG state, step
and history are saved atomically every ``checkpoint_every`` steps. A run killed at any moment and
started again with the same settings and data continues from its last checkpoint and ends with the same
weights as an uninterrupted run (bit-identical on the same machine and device).

Outputs in ``out_dir``: ``checkpoint.pt`` (the backbone, for ``syncmatch.load_checkpoint`` and the
features stage), ``state.pt`` (resume data), ``history.parquet`` (loss per step), ``evaluation.parquet``
(held-aside clips), ``curves.png``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import signal
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from manifests import atomic_open
from stages.common.progress import track
from syncmatch import (
    BackboneConfig,
    MultiviewConfig,
    MultiviewModel,
    RansacConfig,
    ResNetBackbone,
    load_checkpoint,
    pose_errors,
)
from syncmatch.checkpoint import backbone_payload

from .clips import ClipLoader, ClipSampler, ClipSpec, clip_ground_truth, frames_fingerprint
from .config import TrainConfig
from .report import plot_curves, write_evaluation, write_history
from .state import TrainStateError, load_state, save_state

log = logging.getLogger("syncpose.train")

#: ``SYNCPOSE_TRAIN_FAULT=<n>``: SIGKILL the process right after the update of step n (before its
#: checkpoint), for the resume tests.
FAULT_ENV = "SYNCPOSE_TRAIN_FAULT"
RANDOM_PARENT = "random"
SUCCESS_DEG, SUCCESS_CM = 5.0, 10.0


@dataclass
class TrainResult:
    """What a run wrote; ``row`` is its ``checkpoints`` manifest row."""

    checkpoint: Path
    state: Path
    history: Path
    evaluation: Path
    plot: Path
    steps: int
    resumed_from: int
    final_loss: float | None
    heldout_loss: float | None
    row: dict[str, Any] = field(default_factory=dict)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def lr_factor(step: int, config: TrainConfig) -> float:
    """Multiplier of the base learning rate at 0-based step ``step``: linear warm-up, then cosine decay."""
    warmup = min(config.warmup, config.steps)
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, config.steps - warmup)
    floor = config.final_lr_ratio
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


def initial_backbone(init: str | Path | None, seed: int) -> tuple[ResNetBackbone, str, str | None]:
    """(backbone, parent, parent sha256): from a checkpoint file, or the default one drawn from ``seed``."""
    if init is None or str(init) == RANDOM_PARENT:
        state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        model = ResNetBackbone(BackboneConfig())
        torch.random.set_rng_state(state)
        return model, RANDOM_PARENT, None
    path = Path(init)
    model, _ = load_checkpoint(path)  # CheckpointError names the file
    return model, str(path.resolve()), file_sha256(path)


def model_config(config: TrainConfig, backbone: BackboneConfig, evaluation: bool = False) -> MultiviewConfig:
    ransac = (RansacConfig(num_hypotheses=256, second_round_hypotheses=256, second_round_seeds=4) if evaluation
              else RansacConfig(num_hypotheses=config.hypotheses, second_round_hypotheses=0))
    return MultiviewConfig(backbone=backbone, ransac=ransac, confidence_threshold=config.confidence_threshold,
                           gart_schedule=config.gart_schedule)


def _maybe_fault(step: int) -> None:
    spec = os.environ.get(FAULT_ENV)
    if spec and int(spec) == step:
        log.warning("%s=%s: killing the process after step %d", FAULT_ENV, spec, step)
        os.kill(os.getpid(), signal.SIGKILL)


def _describe_mismatch(saved: dict, current: dict) -> str:
    keys = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
    return ", ".join(f"{k}: {saved.get(k)!r} -> {current.get(k)!r}" for k in keys[:6]) or "unknown difference"


@torch.no_grad()
def evaluate_clips(backbone: ResNetBackbone, loader: ClipLoader, specs: list[ClipSpec],
                   truth: dict[str, pa.Table] | None, config: TrainConfig, device: torch.device, step: int) -> dict:
    """Register held-aside clips with the current weights: their loss and, where ``truth`` has ground truth
    for every frame, the rotation / translation errors of the synchronized poses (anchored at view 0)."""
    was_training = backbone.training
    backbone.eval()
    model = MultiviewModel(model_config(config, backbone.config, evaluation=True), backbone=backbone)
    losses, rot, trans = [], [], []
    for k, spec in enumerate(specs):
        clip = loader.load(spec, device)
        out = model(clip.images, clip.depth, clip.intrinsics, torch.Generator().manual_seed(_seed(config.seed, 7, k)))
        if torch.isfinite(out.loss):
            losses.append(float(out.loss))
        gt = clip_ground_truth(truth, spec) if truth is not None else None
        if gt is not None:
            r, t = pose_errors(out.world_from_cam.detach().cpu().double(), torch.from_numpy(gt))
            rot.extend(r[1:].tolist())
            trans.extend((100.0 * t[1:]).tolist())
    if was_training:
        backbone.train()
    row = {"step": step, "clips": len(specs), "loss": float(np.mean(losses)) if losses else None,
           "views_with_gt": len(rot)}
    if rot:
        r, t = np.array(rot), np.array(trans)
        row.update(rot_err_mean_deg=float(r.mean()), rot_err_median_deg=float(np.median(r)),
                   trans_err_mean_cm=float(t.mean()), trans_err_median_cm=float(np.median(t)),
                   success_rate=float(np.mean((r < SUCCESS_DEG) & (t < SUCCESS_CM))))
    return row


def _final_loss(history: list[dict]) -> float | None:
    losses = [h["loss"] for h in history[-10:] if h["loss"] is not None]
    return float(np.mean(losses)) if losses else None


def train(
    tables: list[pa.Table],
    out_dir: str | Path,
    config: TrainConfig,
    init: str | Path | None = None,
    *,
    resume: bool = True,
    restart_on_mismatch: bool = False,
    label: str = "train",
    data_fingerprint: str | None = None,
    init_seed: int | None = None,
) -> TrainResult:
    """Train the backbone self-supervised on clips of the sequences in ``tables`` (frames manifests).

    init: a backbone checkpoint to start from (None / "random": seeded random initialisation).
    resume: continue from ``out_dir/state.pt`` when it is there; a state made with other settings, data
    or parent is an error (TrainStateError), or is started over when ``restart_on_mismatch``.
    data_fingerprint: identity of the data (default: a digest of the frames tables' paths and cameras).
    init_seed: seed of the random initialisation when there is no ``init`` (default ``config.seed``).
    Ground truth in ``tables`` is read only to score held-aside clips when ``config.eval_ground_truth``.
    """
    out_dir = Path(out_dir)
    if config.threads:
        torch.set_num_threads(config.threads)
    device = pick_device(config.device)
    tables = [t for t in tables if t.num_rows]
    if not tables:
        raise ValueError("no frames to train on")
    loader = ClipLoader(tables, config.resolution, config.cache_frames)
    lengths = loader.lengths()
    sampler = ClipSampler(lengths, config.views, config.spacing, config.holdout_fraction)
    heldout = sampler.heldout_clips(config.eval_clips, config.seed)
    truth = ({t.column("sequence")[0].as_py(): t.select(["gt_world_from_cam"]) for t in tables
              if "gt_world_from_cam" in t.column_names} if config.eval_ground_truth else None)
    data_fp = data_fingerprint or frames_fingerprint(tables)
    backbone, parent, parent_sha = initial_backbone(init, config.seed if init_seed is None else init_seed)
    identity = {**config.identity(), "data": data_fp, "parent": parent if parent_sha is None else None,
                "init_seed": init_seed, "parent_sha256": parent_sha,
                "backbone": backbone.config.to_dict()}
    run_fp = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:32]

    backbone.to(device).train()
    model = MultiviewModel(model_config(config, backbone.config), backbone=backbone)
    optimizer = torch.optim.AdamW(backbone.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: lr_factor(k, config))
    history: list[dict] = []
    evaluation: list[dict] = []
    start = 0
    paths = {name: out_dir / name for name in ("state.pt", "checkpoint.pt", "history.parquet",
                                               "evaluation.parquet", "curves.png")}
    state_path = paths["state.pt"]
    if state_path.exists() and resume:
        payload = load_state(state_path, map_location=device)
        if payload["run_fingerprint"] != run_fp:
            why = _describe_mismatch(payload.get("identity", {}), identity)
            if not restart_on_mismatch:
                raise TrainStateError(f"{state_path}: made with other settings, data or starting checkpoint ({why}); "
                                      "pass --no-resume to start over, or another --out")
            log.warning("%s: made with other settings (%s); starting over", state_path, why)
            state_path.unlink()
        else:
            backbone.load_state_dict(payload["model"])
            optimizer.load_state_dict(payload["optimizer"])
            scheduler.load_state_dict(payload["scheduler"])
            torch.random.set_rng_state(payload["rng"]["torch"].cpu())
            if device.type == "cuda" and payload["rng"].get("cuda") is not None:
                torch.cuda.set_rng_state(payload["rng"]["cuda"].cpu(), device)
            history, evaluation, start = list(payload["history"]), list(payload["evaluation"]), int(payload["step"])
            log.info("%s: resuming from step %d of %d (%s)", label, start, config.steps, state_path)
    elif state_path.exists():
        log.info("%s: --no-resume: starting over (removing %s)", label, state_path)
        state_path.unlink()
    if start > config.steps:
        raise TrainStateError(f"{state_path}: holds step {start}, beyond the {config.steps} steps asked for")
    log.info("%s: %d sequences (%d frames; %d held-aside clips), %d steps of %d clips x %d views at %dx%d, "
             "spacing %d-%d, device %s, starting from %s", label, len(lengths), sum(lengths.values()), len(heldout),
             config.steps, config.batch, config.views, *config.resolution, *config.spacing, device, parent)

    def save(step: int) -> None:
        extra = {"label": label, "steps": step, "data_fingerprint": data_fp, "parent": parent,
                 "final_loss": _final_loss(history), "resolution": list(config.resolution), "views": config.views,
                 "batch": config.batch, "seed": config.seed, "trained_by": "syncpose train (stages.train)"}
        with atomic_open(paths["checkpoint.pt"], "wb") as handle:
            torch.save(backbone_payload(backbone, extra), handle)
        write_history(history, paths["history.parquet"])
        write_evaluation(evaluation, paths["evaluation.parquet"])
        rng = {"torch": torch.random.get_rng_state(),
               "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None}
        save_state(state_path, {"run_fingerprint": run_fp, "identity": identity, "step": step,
                                "model": backbone.state_dict(), "optimizer": optimizer.state_dict(),
                                "scheduler": scheduler.state_dict(), "rng": rng, "history": history,
                                "evaluation": evaluation, "label": label})

    if start == 0 and heldout:
        evaluation.append(evaluate_clips(backbone, loader, heldout, truth, config, device, 0))
        log.info("%s: before training: %s", label, _eval_line(evaluation[-1]))
    window_start, window_steps = time.perf_counter(), 0
    for step in track(range(start, config.steps), f"train {label}", total=config.steps - start):
        tick = time.perf_counter()
        rng = np.random.default_rng([config.seed & 0xFFFFFFFF, step, 1])
        specs = [sampler.sample(rng) for _ in range(config.batch)]
        optimizer.zero_grad(set_to_none=True)
        total = torch.zeros((), device=device)
        for b, spec in enumerate(specs):
            clip = loader.load(spec, device)
            out = model(clip.images, clip.depth, clip.intrinsics,
                        torch.Generator().manual_seed(_seed(config.seed, step, b)))
            total = total + out.loss / config.batch
        loss = float(total.detach())
        lr = optimizer.param_groups[0]["lr"]
        skipped = not math.isfinite(loss) or not total.requires_grad
        grad_norm = None
        if not skipped:
            total.backward()
            norm = torch.nn.utils.clip_grad_norm_(backbone.parameters(),
                                                  config.grad_clip if config.grad_clip > 0 else float("inf"))
            grad_norm = float(norm)
            if math.isfinite(grad_norm):
                optimizer.step()
            else:
                skipped = True
        if skipped:
            log.warning("%s: step %d skipped (loss %s, gradient norm %s)", label, step + 1, loss, grad_norm)
        scheduler.step()
        done = step + 1
        history.append({"step": done, "loss": loss if math.isfinite(loss) else None, "lr": lr,
                        "grad_norm": grad_norm, "skipped": skipped, "seconds": time.perf_counter() - tick})
        window_steps += 1
        _maybe_fault(done)
        if done % config.log_every == 0 or done == config.steps:
            rate = window_steps / max(1e-9, time.perf_counter() - window_start)
            log.info("%s: step %d/%d loss %.4f (last %d: %.4f) lr %.2e grad %.3g, %.2f steps/s", label, done,
                     config.steps, loss, min(10, len(history)), _final_loss(history) or float("nan"), lr,
                     grad_norm or float("nan"), rate)
            window_start, window_steps = time.perf_counter(), 0
        if heldout and (done % config.eval_every == 0 or done == config.steps):
            evaluation.append(evaluate_clips(backbone, loader, heldout, truth, config, device, done))
            log.info("%s: step %d held-aside: %s", label, done, _eval_line(evaluation[-1]))
        if done % config.checkpoint_every == 0 or done == config.steps:
            save(done)
    if not state_path.exists() or start == config.steps:
        save(config.steps)  # a finished run found again: make sure every output is there
    plot_curves(history, evaluation, paths["curves.png"], f"{label}: {config.steps} steps")
    final = _final_loss(history)
    held = evaluation[-1]["loss"] if evaluation else None
    row = {
        "label": label, "path": str(paths["checkpoint.pt"].resolve()), "sha256": file_sha256(paths["checkpoint.pt"]),
        "parent": parent, "parent_sha256": parent_sha, "steps": config.steps, "data_fingerprint": data_fp,
        "sequences": sorted(lengths), "num_frames": int(sum(lengths.values())), "final_loss": final,
        "heldout_loss": held, "height": config.resolution[0], "width": config.resolution[1], "views": config.views,
        "batch": config.batch, "lr": config.lr, "seed": config.seed, "device": str(device),
        "train_seconds": float(sum(h["seconds"] for h in history)),
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    log.info("%s: done, %d steps, final loss %s, %s", label, config.steps,
             "n/a" if final is None else f"{final:.4f}", paths["checkpoint.pt"])
    return TrainResult(paths["checkpoint.pt"], state_path, paths["history.parquet"], paths["evaluation.parquet"],
                       paths["curves.png"], config.steps, start, final, held, row)


def _eval_line(row: dict) -> str:
    text = f"{row['clips']} clips, loss {row['loss']:.4f}" if row.get("loss") is not None else f"{row['clips']} clips"
    if row.get("rot_err_mean_deg") is not None:
        text += (f", rotation median {row['rot_err_median_deg']:.2f} deg, translation median "
                 f"{row['trans_err_median_cm']:.2f} cm, success {100 * row['success_rate']:.0f}%")
    return text
