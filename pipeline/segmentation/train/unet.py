"""A small U-Net (PyTorch): 4 levels, base width ``w`` (w, 2w, 4w, 8w), BatchNorm, bilinear up."""

from __future__ import annotations

import torch
from torch import nn


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """U-Net for (N, C, H, W) input with H, W multiples of 8; returns (N, K, H, W) logits."""

    def __init__(self, in_channels: int, n_classes: int, width: int = 8) -> None:
        super().__init__()
        w = width
        self.e1, self.e2 = _block(in_channels, w), _block(w, 2 * w)
        self.e3, self.e4 = _block(2 * w, 4 * w), _block(4 * w, 8 * w)
        self.d3, self.d2 = _block(12 * w, 4 * w), _block(6 * w, 2 * w)
        self.d1 = _block(3 * w, w)
        self.head = nn.Conv2d(w, n_classes, 1)
        self.pool = nn.MaxPool2d(2)
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.e1(x)
        x2 = self.e2(self.pool(x1))
        x3 = self.e3(self.pool(x2))
        x4 = self.e4(self.pool(x3))
        y = self.d3(torch.cat([self.up(x4), x3], 1))
        y = self.d2(torch.cat([self.up(y), x2], 1))
        y = self.d1(torch.cat([self.up(y), x1], 1))
        return self.head(y)
