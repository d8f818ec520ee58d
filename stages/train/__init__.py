"""Self-supervised training of the SyncMatch backbone on RGB-D video (no pose labels), and fine-tuning.

:func:`train` samples clips of N views from frames manifests (:class:`ClipSampler`, :class:`ClipLoader`),
minimises the multiview registration loss of ``syncmatch.MultiviewModel`` with AdamW (warm-up, cosine
decay, gradient clipping), checkpoints atomically and resumes after a kill; it writes a backbone
checkpoint the features stage loads, the loss curve and a held-aside registration metric.

On the keypoint path (rootsift), :mod:`.keypoint_finetune` trains a small residual descriptor on RootSIFT
from geometric correspondences of pass 0 (:mod:`.keypoint_pairs`, :mod:`.keypoint_descriptor`), on CPU.
"""

from .clips import Clip, ClipLoader, ClipSampler, ClipSpec, clip_ground_truth, frames_fingerprint
from .config import FinetuneConfig, TrainConfig
from .export import export_half
from .keypoint_descriptor import KeypointFinetuneConfig, ResidualDescriptor, load_descriptor_checkpoint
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
