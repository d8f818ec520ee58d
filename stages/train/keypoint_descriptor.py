"""A small descriptor model on top of RootSIFT, trained per dataset from geometric correspondences (CPU).

:class:`ResidualDescriptor` maps a RootSIFT vector d [128] to normalize(d + MLP(d)); the MLP's last layer
starts at zero, so the untrained model *is* RootSIFT. :func:`train_descriptor` minimises a HardNet-style
triplet margin loss: each positive pair (a, p) against the hardest in-batch negative of a and of p
(keypoints whose world points lie within ``negative_radius_m`` of the anchor's are not negatives: they may
be the same surface point). A batch draws its positives from a few frame pairs, so most negatives come
from the same two images (hard ones). Step k's batch comes from a generator seeded by (seed, k), and the
model, optimizer, step, elapsed time and loss history are saved atomically every ``checkpoint_every``
steps, so a killed run resumes and ends with the same weights as an uninterrupted one (bit for bit at
the same thread count). Training runs a step budget derived from the data (:meth:`KeypointFinetuneConfig.step_budget`),
so its result does not depend on the machine; ``budget_s`` seconds of training are a cap that only a
machine much slower than the estimator's own pace reaches (a warning says so: then the result does).
"""

from __future__ import annotations

import logging
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from manifests import atomic_open
from stages.common import InputError
from stages.common.progress import track

from .config import KeypointFinetuneConfig  # defined there (no torch); re-exported
from .keypoint_pairs import Positives
from .loop import file_sha256
from .state import TrainStateError, load_state, save_state

log = logging.getLogger("syncpose.train")

CHECKPOINT_FORMAT = "syncpose.keypoint_descriptor"
CHECKPOINT_VERSION = 1
#: ``SYNCPOSE_TRAIN_FAULT=<n>``: SIGKILL right after the update of step n (the resume tests).
FAULT_ENV = "SYNCPOSE_TRAIN_FAULT"


class ResidualDescriptor(torch.nn.Module):
    """d [B x D] -> normalize(d + W2 relu(W1 d + b1) + b2); W2, b2 start at zero (the identity)."""

    def __init__(self, dim: int = 128, hidden: int = 256) -> None:
        super().__init__()
        self.dim, self.hidden = dim, hidden
        self.fc1 = torch.nn.Linear(dim, hidden)
        self.fc2 = torch.nn.Linear(hidden, dim)
        torch.nn.init.zeros_(self.fc2.weight)
        torch.nn.init.zeros_(self.fc2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x + self.fc2(F.relu(self.fc1(x))), dim=-1)


def seeded_model(seed: int, dim: int = 128, hidden: int = 256) -> ResidualDescriptor:
    """The untrained model with its first layer drawn from ``seed`` (the global torch RNG is left as it was)."""
    state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    model = ResidualDescriptor(dim, hidden)
    torch.random.set_rng_state(state)
    return model


def is_identity(model: ResidualDescriptor) -> bool:
    """True when the model's residual is zero: it gives back RootSIFT (the untrained model was kept)."""
    return bool((model.fc2.weight == 0).all() and (model.fc2.bias == 0).all())


@torch.no_grad()
def describe(model: ResidualDescriptor, descriptors: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """RootSIFT descriptors [K x D] (any float dtype) -> adapted descriptors [K x D] float32, unit norm."""
    model.eval()
    out = np.empty((len(descriptors), model.dim), dtype=np.float32)
    for s in range(0, len(descriptors), chunk):
        x = torch.from_numpy(np.asarray(descriptors[s: s + chunk], dtype=np.float32))
        out[s: s + chunk] = model(x).numpy()
    return out


def save_descriptor_checkpoint(path: Path, model: ResidualDescriptor, meta: dict[str, Any]) -> Path:
    """Write the model atomically (weights + plain metadata: no time stamps, so reruns are bit-identical)."""
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "dim": model.dim, "hidden": model.hidden,
               "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()}, "meta": meta}
    with atomic_open(path, "wb") as handle:
        torch.save(payload, handle)
    return Path(path)


def load_descriptor_checkpoint(path: str | Path) -> tuple[ResidualDescriptor, dict[str, Any]]:
    """A descriptor checkpoint -> (model in eval mode, its metadata); any problem -> InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "keypoint descriptor checkpoint does not exist; re-run the finetune stage")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises several types for unreadable files
        raise InputError(path, f"not a readable keypoint descriptor checkpoint (truncated or corrupt?): {exc}; "
                         "re-run `syncpose annotate` with --force --from finetune") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a keypoint descriptor checkpoint (format "
                         f"{payload.get('format') if isinstance(payload, dict) else None!r})")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise InputError(path, f"keypoint descriptor checkpoint version {payload.get('version')!r} is not "
                         f"{CHECKPOINT_VERSION}")
    try:
        model = ResidualDescriptor(int(payload["dim"]), int(payload["hidden"]))
        model.load_state_dict(payload["state_dict"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise InputError(path, f"keypoint descriptor checkpoint has unusable weights: {exc}") from exc
    return model.eval(), dict(payload.get("meta") or {})


def triplet_loss(a: torch.Tensor, p: torch.Tensor, same_place: torch.Tensor, margin: float) -> torch.Tensor:
    """HardNet-style loss: a, p [B x D] unit descriptors of B positive pairs; same_place [B x B] bool marks
    pairs that must not serve as negatives (the diagonal included) -> scalar."""
    dist = torch.sqrt(torch.clamp(2.0 - 2.0 * a @ p.T, min=1e-8))  # [B x B]
    pos = dist.diagonal()
    masked = dist.masked_fill(same_place, float("inf"))
    neg = torch.minimum(masked.min(dim=1).values, masked.min(dim=0).values)
    return F.relu(margin + pos - neg).mean()


def infonce_loss(a: torch.Tensor, p: torch.Tensor, same_place: torch.Tensor, temperature: float) -> torch.Tensor:
    """InfoNCE: each positive against every in-batch negative of a (rows) and of p (columns); a, p [B x D]
    unit descriptors, same_place [B x B] bool pairs that are not negatives (the diagonal is the positive)."""
    logits = (a @ p.T) / temperature
    eye = torch.eye(len(a), dtype=torch.bool)
    logits = logits.masked_fill(same_place & ~eye, float("-inf"))
    target = torch.arange(len(a))
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def sample_batch(positives: Positives, batch: int, pairs_per_batch: int, rng: np.random.Generator) -> np.ndarray:
    """Indices [<= B] into ``positives``: from ``pairs_per_batch`` frame pairs drawn by their size."""
    counts = np.bincount(positives.pair, minlength=len(positives.frame_pairs))
    chosen = rng.choice(len(counts), size=min(pairs_per_batch, int((counts > 0).sum())), replace=False,
                        p=counts / counts.sum())
    per = max(1, batch // len(chosen))
    picks = []
    for c in np.sort(chosen):
        members = np.flatnonzero(positives.pair == c)
        picks.append(members if len(members) <= per else rng.choice(members, size=per, replace=False))
    return np.concatenate(picks)


def batch_loss(model: ResidualDescriptor, descriptors: np.ndarray, positives: Positives, idx: np.ndarray,
               config: KeypointFinetuneConfig) -> torch.Tensor:
    """The loss of the positives ``idx``; descriptors: [K x D] the stacked stores' RootSIFT rows."""
    a = model(torch.from_numpy(np.asarray(descriptors[positives.rows_a[idx]], dtype=np.float32)))
    p = model(torch.from_numpy(np.asarray(descriptors[positives.rows_b[idx]], dtype=np.float32)))
    world = torch.from_numpy(positives.world[idx])
    pair = torch.from_numpy(positives.pair[idx].astype(np.int64))
    near = (torch.cdist(world, world) < config.negative_radius_m) & (pair[:, None] == pair[None, :])
    same = near | torch.eye(len(idx), dtype=torch.bool)
    if config.loss == "infonce":
        return infonce_loss(a, p, same, config.temperature)
    return triplet_loss(a, p, same, config.margin)


@torch.no_grad()
def evaluation_loss(model: ResidualDescriptor, descriptors: np.ndarray, positives: Positives,
                    config: KeypointFinetuneConfig) -> float | None:
    """Mean loss over the frame pairs of ``positives`` (each pair one batch), None when there are none."""
    if len(positives) == 0:
        return None
    model.eval()
    losses = []
    for c in range(len(positives.frame_pairs)):
        idx = np.flatnonzero(positives.pair == c)[: config.batch]
        if len(idx) >= 2:
            losses.append(float(batch_loss(model, descriptors, positives, idx, config)))
    return float(np.mean(losses)) if losses else None


@torch.no_grad()
def matching_score(model: ResidualDescriptor, descriptors: np.ndarray, validation: Positives, ratio: float) -> int:
    """Correct matches of the ratio test (cosine distance, ``ratio``) with mutual check over the frame pairs
    of ``validation`` (which needs ``ranges``): a match is correct when it is one of the geometric positives."""
    model.eval()
    k = len(descriptors)
    truth = np.unique(validation.rows_a * k + validation.rows_b)
    total = 0
    for a0, a1, b0, b1 in np.asarray(validation.ranges):
        if a1 - a0 < 1 or b1 - b0 < 2:
            continue
        a = model(torch.from_numpy(np.asarray(descriptors[a0:a1], dtype=np.float32)))
        b = model(torch.from_numpy(np.asarray(descriptors[b0:b1], dtype=np.float32)))
        dist = 1.0 - a @ b.T
        d2, nn = dist.topk(2, dim=1, largest=False)
        back = dist.argmin(dim=0)
        ok = (d2[:, 0] < ratio * d2[:, 1]) & (back[nn[:, 0]] == torch.arange(len(a)))
        keys = (a0 + np.flatnonzero(ok.numpy())) * k + (b0 + nn[:, 0].numpy()[ok.numpy()])
        total += int(np.isin(keys, truth).sum())
    return total


@dataclass
class DescriptorTrainResult:
    checkpoint: Path
    steps: int
    resumed_from: int
    final_loss: float | None
    heldout_loss_before: float | None
    heldout_loss: float | None
    train_seconds: float
    stopped_by_budget: bool
    history: list[float] = field(default_factory=list)
    best_step: int | None = None  # the step of the kept model (None: no validation, the last one)
    score_rootsift: int | None = None  # correct validation matches of the untrained model
    score_best: int | None = None  # ... of the kept one


def train_descriptor(descriptors: np.ndarray, positives: Positives, out_dir: Path, config: KeypointFinetuneConfig,
                     seed: int, budget_s: float, heldout: Positives | None = None, run_fingerprint: str = "",
                     meta: dict[str, Any] | None = None, validation: Positives | None = None,
                     steps: int | None = None) -> DescriptorTrainResult:
    """Train the residual descriptor on ``positives`` (rows of ``descriptors`` [K x D]) for ``steps`` steps
    (default ``config.steps``), ``budget_s`` seconds at most; writes
    ``out_dir/checkpoint.pt`` (the model) and resumes from ``out_dir/state.pt`` when it belongs to this run
    (same ``run_fingerprint``); a state of another run, or an unreadable one, is logged and started over.
    With ``validation`` positives (with ``ranges``), the best-scoring model (:func:`matching_score`) is kept."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    threads_before = torch.get_num_threads()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    try:
        return _train(descriptors, positives, out_dir, config, seed, budget_s, heldout, run_fingerprint, meta,
                      validation if validation is not None and len(validation) and validation.ranges is not None else None,
                      config.steps if steps is None else int(steps))
    finally:
        torch.set_num_threads(threads_before)


def _train(descriptors: np.ndarray, positives: Positives, out_dir: Path, config: KeypointFinetuneConfig, seed: int,
           budget_s: float, heldout: Positives | None, run_fingerprint: str, meta: dict[str, Any] | None,
           validation: Positives | None, max_steps: int) -> DescriptorTrainResult:
    state_path, ckpt_path = out_dir / "state.pt", out_dir / "checkpoint.pt"
    model = seeded_model(seed, descriptors.shape[1], config.hidden)
    heldout_before = evaluation_loss(model, descriptors, heldout, config) if heldout is not None else None
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    step, elapsed, history = 0, 0.0, []
    score_rootsift = matching_score(model, descriptors, validation, config.ratio) if validation is not None else None
    best = {"step": 0, "score": score_rootsift, "model": {k: v.clone() for k, v in model.state_dict().items()}}
    if state_path.exists():
        try:
            state = load_state(state_path)
            if state["run_fingerprint"] != run_fingerprint:
                log.info("%s belongs to another fine-tuning; starting over", state_path)
            else:
                model.load_state_dict(state["model"])
                optimizer.load_state_dict(state["optimizer"])
                step, elapsed, history = int(state["step"]), float(state["elapsed_s"]), list(state["history"])
                best = {"step": int(state["best_step"]), "score": state["best_score"], "model": state["best_model"]}
        except (TrainStateError, KeyError, RuntimeError, ValueError) as exc:
            log.warning("cannot resume from %s (%s); starting over", state_path, exc)
    resumed_from = step
    fault = int(os.environ.get(FAULT_ENV, "0") or 0)

    def save() -> None:
        save_state(state_path, {"step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                                "scheduler": {}, "rng": torch.zeros(0), "history": history, "elapsed_s": elapsed,
                                "run_fingerprint": run_fingerprint, "best_step": best["step"],
                                "best_score": best["score"], "best_model": best["model"]})

    def validate() -> None:
        if validation is None:
            return
        score = matching_score(model, descriptors, validation, config.ratio)
        if score > best["score"]:
            best.update(step=step, score=score, model={k: v.clone() for k, v in model.state_dict().items()})
        model.train()

    stopped = False
    if len(positives) >= 2:
        model.train()
        for _ in track(range(step, max_steps), "finetune descriptor"):
            if elapsed >= budget_s:
                stopped = True
                break
            start = time.perf_counter()
            rng = np.random.default_rng([seed, step])
            idx = sample_batch(positives, config.batch, config.pairs_per_batch, rng)
            loss = batch_loss(model, descriptors, positives, idx, config) if len(idx) >= 2 else None
            if loss is not None:
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                history.append(float(loss.detach()))
            step += 1
            if fault and step == fault:
                os.kill(os.getpid(), signal.SIGKILL)
            if step % config.eval_every == 0:
                validate()
            elapsed += time.perf_counter() - start  # the validation counts against the budget too
            if step % config.checkpoint_every == 0:
                save()
        if stopped:
            log.warning("descriptor training reached its time cap of %.1f s at step %d of its %d: this machine "
                        "trains slowly for its estimator's pace, and the checkpoint now depends on its speed "
                        "(raise keypoint_finetune.budget_s for one that does not)", budget_s, step, max_steps)
        if step % config.eval_every:
            validate()  # the last model, when it was not scored at its step
    else:
        log.warning("fewer than two geometric positives: the descriptor stays RootSIFT")
    save()
    if validation is not None and best["step"] != 0 and best["score"] < (1 + config.min_validation_gain) * score_rootsift:
        log.info("validation: the model of step %d matched %d correctly against RootSIFT's %d, a gain under %.0f%%: "
                 "keeping RootSIFT (pass 1 would cost a whole estimator pass for it)", best["step"], best["score"],
                 score_rootsift, 100 * config.min_validation_gain)
        best = {"step": 0, "score": score_rootsift,
                "model": seeded_model(seed, descriptors.shape[1], config.hidden).state_dict()}
    if validation is not None:
        model.load_state_dict(best["model"])
        log.info("validation: %d correct matches with RootSIFT, %d with the model of step %d (kept)",
                 score_rootsift, best["score"], best["step"])
    heldout_after = evaluation_loss(model, descriptors, heldout, config) if heldout is not None else None
    save_descriptor_checkpoint(ckpt_path, model, {**(meta or {}), "steps": step, "seed": seed,
                                                  "best_step": best["step"] if validation is not None else step})
    tail = history[-10:]
    return DescriptorTrainResult(ckpt_path, step, resumed_from, float(np.mean(tail)) if tail else None, heldout_before,
                                 heldout_after, elapsed, stopped, history,
                                 best["step"] if validation is not None else None, score_rootsift,
                                 best["score"] if validation is not None else None)
