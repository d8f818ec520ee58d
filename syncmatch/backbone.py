"""Modified ResNet-18 feature extractor (output stride 4, no max-pool), written from scratch."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class BackboneConfig:
    """ResNet-18-style encoder. Strides: stem 2, layer1 2, layers 2-4 1 -> output stride 4."""

    stem_width: int = 64
    layer_widths: tuple[int, int, int, int] = (64, 64, 96, 128)
    blocks_per_layer: tuple[int, int, int, int] = (2, 2, 2, 2)
    feature_dim: int = 128  # a 1x1 projection is added when layer_widths[-1] differs

    def __post_init__(self) -> None:
        if len(self.layer_widths) != 4 or len(self.blocks_per_layer) != 4:
            raise ValueError(f"BackboneConfig: need 4 layer widths and 4 block counts, got {self}")
        if min(self.layer_widths) < 1 or self.stem_width < 1 or self.feature_dim < 1:
            raise ValueError(f"BackboneConfig: widths must be positive, got {self}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> "BackboneConfig":
        known = {f: data[f] for f in cls.__dataclass_fields__ if f in data}
        for key in ("layer_widths", "blocks_per_layer"):
            if key in known:
                known[key] = tuple(int(x) for x in known[key])
        return cls(**known)


OUTPUT_STRIDE = 4


class BasicBlock(nn.Module):
    """Two 3x3 conv-BN layers with identity (or 1x1-projected) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.shortcut = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B x C_in x H x W] -> [B x C_out x H/stride x W/stride]"""
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class ResNetBackbone(nn.Module):
    """images [B x 3 x H x W] in [0, 1] -> features [B x feature_dim x ceil(H/4) x ceil(W/4)].

    Images are mapped to [-1, 1] inside. Output features have the per-pixel channel mean
    removed and are L2-normalised over channels.
    """

    def __init__(self, config: BackboneConfig = BackboneConfig()) -> None:
        super().__init__()
        self.config = config
        self.stem = nn.Sequential(
            nn.Conv2d(3, config.stem_width, 7, 2, 3, bias=False),
            nn.BatchNorm2d(config.stem_width),
            nn.ReLU(inplace=True),
        )
        layers = []
        in_ch = config.stem_width
        for index, (width, blocks) in enumerate(zip(config.layer_widths, config.blocks_per_layer)):
            stride = 2 if index == 0 else 1
            stage = [BasicBlock(in_ch, width, stride)] + [BasicBlock(width, width, 1) for _ in range(blocks - 1)]
            layers.append(nn.Sequential(*stage))
            in_ch = width
        self.layers = nn.Sequential(*layers)
        self.head: nn.Module = nn.Identity()
        if in_ch != config.feature_dim:
            self.head = nn.Conv2d(in_ch, config.feature_dim, 1)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming-normal convolutions (fan_out, ReLU); BatchNorm weight 1, bias 0."""
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: [B x 3 x H x W] in [0, 1] -> [B x D x ceil(H/4) x ceil(W/4)] unit-norm features"""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B x 3 x H x W], got {tuple(images.shape)}")
        x = images * 2.0 - 1.0
        x = self.head(self.layers(self.stem(x)))
        x = x - x.mean(dim=1, keepdim=True)
        return F.normalize(x, dim=1, eps=1e-6)
