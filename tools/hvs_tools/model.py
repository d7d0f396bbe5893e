"""The DLBVS network: a compact CNN trained from scratch (the paper fine-tunes ImageNet VGG-16,
whose weights cannot be fetched here). Input: target and current image stacked, (B, 6, h, w),
normalised. Two coordinate channels are added inside the network (CoordConv) and the final
feature map is flattened rather than pooled, so the network keeps where things are in the image.
Output: the two mapped labels tanh(k (q - q*)) (linear layer, scaled by 0.1 to match their
+-0.13 range at initialisation).
"""

from __future__ import annotations

import torch
from torch import nn

OUTPUT_SCALE = 0.1


def conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class DlbvsNet(nn.Module):
    """``unshuffle``: space-to-depth factor applied first (pixel_unshuffle), so the convolutions
    run on a small map with many channels, which tract executes efficiently (measured with
    ``hvs bench dlbvs``: 1.5 ms instead of 2.1 ms for a plain strided stem of similar size)."""

    def __init__(self, height: int, width: int, width_mult: int = 1, unshuffle: int = 4):
        super().__init__()
        self.unshuffle = unshuffle
        h, w = height // unshuffle, width // unshuffle
        ys = torch.linspace(-1.0, 1.0, h).view(1, 1, h, 1).expand(1, 1, h, w)
        xs = torch.linspace(-1.0, 1.0, w).view(1, 1, 1, w).expand(1, 1, h, w)
        self.register_buffer("coords", torch.cat([xs, ys], dim=1).contiguous(), persistent=False)
        c = [64 * width_mult, 64 * width_mult, 96 * width_mult]
        # 112x112x6 -> 28x28x96 (+2 coordinates) -> strides 1, 2, 2, 1 -> a 7x7 map, flattened.
        self.features = nn.Sequential(
            conv(6 * unshuffle * unshuffle + 2, c[0], 1),
            conv(c[0], c[1], 2),
            conv(c[1], c[2], 2),
            conv(c[2], 32, 1),
        )
        fh, fw = h, w
        for _ in range(2):
            fh, fw = (fh + 1) // 2, (fw + 1) // 2
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(32 * fh * fw, 256),
            nn.ReLU(inplace=True),
            nn.Linear(256, 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.unshuffle > 1:
            x = nn.functional.pixel_unshuffle(x, self.unshuffle)
        coords = self.coords.expand(x.shape[0], -1, -1, -1)
        return self.head(self.features(torch.cat([x, coords], dim=1))) * OUTPUT_SCALE
