"""Self-supervised training of the SyncMatch backbone on RGB-D video (no pose labels), and fine-tuning.

:func:`train` samples clips of N views from frames manifests (:class:`ClipSampler`, :class:`ClipLoader`),
minimises the multiview registration loss of ``syncmatch.MultiviewModel`` with AdamW (warm-up, cosine
decay, gradient clipping), checkpoints atomically and resumes after a kill; it writes a backbone
checkpoint the features stage loads, the loss curve and a held-aside registration metric.

On the keypoint path (rootsift), :mod:`.keypoint_finetune` trains a small residual descriptor on RootSIFT
from geometric correspondences of pass 0 (:mod:`.keypoint_pairs`, :mod:`.keypoint_descriptor`), on CPU.

Importing the package imports no torch: the settings (:mod:`.config`) are read eagerly, the rest is
loaded on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from stages.common.lazy import lazy_exports

from .config import FinetuneConfig, KeypointFinetuneConfig, TrainConfig

if TYPE_CHECKING:
    from .clips import Clip, ClipLoader, ClipSampler, ClipSpec, clip_ground_truth, frames_fingerprint
    from .export import export_half
    from .keypoint_descriptor import ResidualDescriptor, load_descriptor_checkpoint
    from .loop import FAULT_ENV, TrainResult, evaluate_clips, file_sha256, initial_backbone, lr_factor, train
    from .state import TrainStateError, load_state, save_state

__all__ = [
    "FAULT_ENV",
    "Clip",
    "ClipLoader",
    "ClipSampler",
    "ClipSpec",
    "FinetuneConfig",
    "KeypointFinetuneConfig",
    "ResidualDescriptor",
    "TrainConfig",
    "TrainResult",
    "TrainStateError",
    "clip_ground_truth",
    "evaluate_clips",
    "export_half",
    "file_sha256",
    "frames_fingerprint",
    "initial_backbone",
    "load_descriptor_checkpoint",
    "load_state",
    "lr_factor",
    "save_state",
    "train",
]

_SUBMODULES = {
    ".clips": ("Clip", "ClipLoader", "ClipSampler", "ClipSpec", "clip_ground_truth", "frames_fingerprint"),
    ".export": ("export_half",),
    ".keypoint_descriptor": ("ResidualDescriptor", "load_descriptor_checkpoint"),
    ".loop": ("FAULT_ENV", "TrainResult", "evaluate_clips", "file_sha256", "initial_backbone", "lr_factor", "train"),
    ".state": ("TrainStateError", "load_state", "save_state"),
}
__getattr__, __dir__ = lazy_exports(
    __name__, {name: module for module, names in _SUBMODULES.items() for name in names}, globals())
