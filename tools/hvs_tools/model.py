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
    def __init__(self, height: int, width: int, width_mult: int = 1):
        super().__init__()
        c = [16 * width_mult, 32 * width_mult, 48 * width_mult, 64 * width_mult, 96 * width_mult]
        ys = torch.linspace(-1.0, 1.0, height).view(1, 1, height, 1).expand(1, 1, height, width)
        xs = torch.linspace(-1.0, 1.0, width).view(1, 1, 1, width).expand(1, 1, height, width)
        self.register_buffer("coords", torch.cat([xs, ys], dim=1).contiguous(), persistent=False)
        # Strides 2, 1, 2, 2, 2, 1: a 112x112 input ends as a 7x7 map that is flattened.
        self.features = nn.Sequential(
            conv(8, c[0], 2),
            conv(c[0], c[1], 1),
            conv(c[1], c[2], 2),
            conv(c[2], c[3], 2),
            conv(c[3], c[4], 2),
            conv(c[4], 32, 1),
        )
        fh, fw = height, width
        for _ in range(4):
            fh, fw = (fh + 1) // 2, (fw + 1) // 2
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(32 * fh * fw, 256),
            nn.ReLU(inplace=True),
            nn.Linear(256, 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        coords = self.coords.expand(x.shape[0], -1, -1, -1)
        return self.head(self.features(torch.cat([x, coords], dim=1))) * OUTPUT_SCALE
