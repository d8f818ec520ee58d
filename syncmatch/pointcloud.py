"""Feature point clouds: one 3D point per feature cell, in the camera frame."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class PointCloudConfig:
    """Depth validity range in metres (a cell is valid iff min_depth < z < max_depth)."""

    min_depth: float = 1e-3
    max_depth: float = 20.0


def cell_pixel_coordinates(
    height: int, width: int, stride: int, image_height: int, image_width: int, device=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer pixel sampled for each feature cell: the pixel at the cell centre.

    Pixel convention: (0, 0) is the centre of the top-left pixel. Cell (r, c) covers pixels
    [stride*r, stride*r + stride - 1]; its centre pixel is stride*r + stride // 2 (clamped to the image).

    -> (rows [h], cols [w]) long
    """
    rows = (torch.arange(height, device=device) * stride + stride // 2).clamp_max(image_height - 1)
    cols = (torch.arange(width, device=device) * stride + stride // 2).clamp_max(image_width - 1)
    return rows, cols


def feature_pointcloud(
    features: torch.Tensor,
    depth: torch.Tensor,
    intrinsics: torch.Tensor,
    config: PointCloudConfig = PointCloudConfig(),
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lift a feature grid to camera-frame points: x = z * K^-1 [u, v, 1]^T.

    The stride is image size / grid size (4 for the backbone). Depth is read at each cell's
    centre pixel (see `cell_pixel_coordinates`), so a point is an actual depth measurement.

    features: [B x D x h x w], depth: [B x H x W] or [B x 1 x H x W] (metres, 0 = invalid),
    intrinsics: [B x 3 x 3] (pixels of the H x W image)
    -> (points [B x h*w x 3], feats [B x h*w x D], valid [B x h*w] bool)
    """
    if depth.ndim == 4:
        if depth.shape[1] != 1:
            raise ValueError(f"depth must be [B x H x W] or [B x 1 x H x W], got {tuple(depth.shape)}")
        depth = depth[:, 0]
    batch, dim, h, w = features.shape
    if depth.shape[0] != batch or intrinsics.shape != (batch, 3, 3):
        raise ValueError(
            f"batch mismatch: features {tuple(features.shape)}, depth {tuple(depth.shape)}, "
            f"intrinsics {tuple(intrinsics.shape)} (expected [B x 3 x 3])"
        )
    img_h, img_w = depth.shape[-2:]
    stride = round(img_h / h)
    if stride < 1 or -(-img_h // stride) != h or -(-img_w // stride) != w:
        raise ValueError(f"feature grid {h}x{w} does not tile a {img_h}x{img_w} depth map with a common stride")
    rows, cols = cell_pixel_coordinates(h, w, stride, img_h, img_w, device=features.device)
    z = depth[:, rows][:, :, cols].to(features.dtype)  # [B x h x w]
    v, u = torch.meshgrid(rows.to(features.dtype), cols.to(features.dtype), indexing="ij")
    k = intrinsics.to(features.dtype)
    fx, fy = k[:, 0, 0].view(-1, 1, 1), k[:, 1, 1].view(-1, 1, 1)
    cx, cy = k[:, 0, 2].view(-1, 1, 1), k[:, 1, 2].view(-1, 1, 1)
    skew = k[:, 0, 1].view(-1, 1, 1)
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    points = torch.stack([x * z, y * z, z], dim=-1).reshape(batch, h * w, 3)
    valid = (torch.isfinite(z) & (z > config.min_depth) & (z < config.max_depth)).reshape(batch, h * w)
    points = torch.where(valid.unsqueeze(-1), points, torch.zeros_like(points))
    feats = features.flatten(2).transpose(1, 2)
    return points, feats, valid
