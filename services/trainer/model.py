"""GraspPointCNN (paper §3.4) in torch: scores one 9x32x32 grasp-candidate patch.

The network returns a logit (training uses BCEWithLogits); `ScoreModel` appends the sigmoid for
export. Per-channel standardisation is a buffer inside the model, so exported graphs take raw
patches and the normalisation travels with the weights.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from torch import nn

from shared.patch_spec import PATCH_CHANNELS, PatchSpec

__all__ = [
    "Standardise",
    "EncoderBlock",
    "SpatialAttention",
    "GraspPointCNN",
    "ScoreModel",
    "count_parameters",
    "with_memory_format",
]

log = logging.getLogger(__name__)


class Standardise(nn.Module):
    """(x - mean) / std per channel; buffers, not parameters, so the optimiser never moves them."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, mean: Sequence[float], std: Sequence[float]) -> None:
        super().__init__()
        if len(mean) != len(std):
            raise ValueError(f"mean and std lengths differ: {len(mean)} vs {len(std)}")
        if any(s <= 0 for s in std):
            raise ValueError("std must be > 0")
        self.register_buffer("mean", torch.tensor(list(mean), dtype=torch.float32).view(1, -1, 1, 1))
        self.register_buffer("std", torch.tensor(list(std), dtype=torch.float32).view(1, -1, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class EncoderBlock(nn.Sequential):
    """conv 3x3 (stride 1, pad 1) -> BatchNorm -> ReLU -> MaxPool 2x2: halves H and W."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            # No conv bias: BatchNorm's shift makes it redundant.
            nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=1, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=2, stride=2),
        )


class SpatialAttention(nn.Module):
    """F ⊙ σ(conv7x7([mean_c(F), max_c(F)])) (paper eq. 9): one weight per spatial position."""

    def __init__(self, kernel_size: int = 7) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size=kernel_size, padding=kernel_size // 2)

    def attention_map(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return torch.sigmoid(self.conv(pooled))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.attention_map(x)


class GraspPointCNN(nn.Module):
    """3 encoder blocks (32/64/128) -> spatial attention -> GAP -> FC 128 -> FC 64 -> 1 logit."""

    def __init__(
        self,
        in_channels: int = len(PATCH_CHANNELS),
        widths: Sequence[int] = (32, 64, 128),
        fc_widths: Sequence[int] = (128, 64),
        mean: Sequence[float] | None = None,
        std: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.standardise = Standardise(
            mean if mean is not None else [0.0] * in_channels,
            std if std is not None else [1.0] * in_channels,
        )
        blocks: list[nn.Module] = []
        prev = in_channels
        for width in widths:
            blocks.append(EncoderBlock(prev, width))
            prev = width
        self.encoder = nn.Sequential(*blocks)
        # Attention after the encoder: on 4x4 maps of 128 features it picks which part of the
        # patch (e.g. the leaf side vs the edge side) matters for this candidate.
        self.attention = SpatialAttention()
        self.pool = nn.AdaptiveAvgPool2d(1)
        head: list[nn.Module] = []
        for width in fc_widths:
            head += [nn.Linear(prev, width), nn.ReLU(inplace=True)]
            prev = width
        head.append(nn.Linear(prev, 1))
        self.head = nn.Sequential(*head)

    @classmethod
    def for_spec(cls, spec: PatchSpec) -> GraspPointCNN:
        return cls(in_channels=len(spec.channels), mean=spec.mean, std=spec.std)

    def set_normalisation(self, mean: Sequence[float], std: Sequence[float]) -> None:
        self.standardise = Standardise(mean, std).to(next(self.parameters()).device)

    def normalisation(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (
            tuple(float(v) for v in self.standardise.mean.flatten()),
            tuple(float(v) for v in self.standardise.std.flatten()),
        )

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Attended feature maps [N, 128, H/8, W/8]."""
        out: torch.Tensor = self.attention(self.encoder(self.standardise(x)))
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw patches [N, C, H, W] -> logits [N, 1]."""
        out: torch.Tensor = self.head(torch.flatten(self.pool(self.features(x)), 1))
        return out


class ScoreModel(nn.Module):
    """The exported graph: raw patches -> probability [N, 1]."""

    def __init__(self, net: GraspPointCNN) -> None:
        super().__init__()
        self.net = net

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(patches))


def with_memory_format(model: GraspPointCNN, memory_format: torch.memory_format) -> GraspPointCNN:
    """Convert the 4-D weights in place (channels_last trains ~1.7x faster on CPU here)."""
    # Module.to accepts memory_format at runtime; torch's stubs do not declare it.
    return model.to(memory_format=memory_format)  # type: ignore[call-overload,no-any-return]


def count_parameters(model: nn.Module, *, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters; BatchNorm running stats and the normaliser are buffers."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
