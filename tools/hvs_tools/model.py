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


def coord_channels(h: int, w: int) -> torch.Tensor:
    """The two CoordConv channels (1, 2, h, w): x then y, each from -1 to 1 across the map."""
    ys = torch.linspace(-1.0, 1.0, h).view(1, 1, h, 1).expand(1, 1, h, w)
    xs = torch.linspace(-1.0, 1.0, w).view(1, 1, 1, w).expand(1, 1, h, w)
    return torch.cat([xs, ys], dim=1).contiguous()


def conv(cin: int, cout: int, stride: int, kernel: int = 3, padding: int | None = None) -> nn.Sequential:
    """Conv (padding ``kernel // 2`` unless given) + batch-norm + ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride,
                  padding=kernel // 2 if padding is None else padding, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class DlbvsNet(nn.Module):
    """``unshuffle``: space-to-depth factor applied first (pixel_unshuffle), so the convolutions
    run on a small map with many channels, which tract executes efficiently (measured with
    ``hvs bench dlbvs``: 1.5 ms instead of 2.1 ms for a plain strided stem of similar size)."""

    def __init__(self, height: int, width: int, width_mult: int = 1, unshuffle: int = 4,
                 stem_channels: int = 64, stem_kernel: int = 3, dropout: float = 0.0,
                 deep_channels: int = 96, head_channels: int = 32, patch: int = 1):
        super().__init__()
        self.unshuffle = unshuffle
        # Training only: drops elements of the last feature map before the head (no parameters,
        # so checkpoints and the exported graph do not depend on it).
        self.dropout = dropout
        h, w = height // unshuffle, width // unshuffle
        self.register_buffer("coords", coord_channels(h, w), persistent=False)
        c = [stem_channels * width_mult, 64 * width_mult, deep_channels * width_mult]
        cin = 6 * unshuffle * unshuffle + 2
        if patch > 1:
            # Patch embedding: a patch x patch conv with stride patch (non-overlapping blocks of the
            # space-to-depth map, one matrix product with a long inner dimension, which tract runs
            # as fast as onnxruntime), then two 3x3 layers at stride 1 on the patch map.
            if h % patch or w % patch:
                raise ValueError(f"a {h}x{w} map does not split into {patch}x{patch} patches")
            self.features = nn.Sequential(
                conv(cin, c[0], patch, patch, padding=0),
                conv(c[0], c[2], 1),
                conv(c[2], head_channels, 1),
            )
            fh, fw = h // patch, w // patch
        else:
            # 112x112x6 -> 28x28x96 (+2 coordinates) -> strides 1, 2, 2, 1 -> a 7x7 map, flattened.
            self.features = nn.Sequential(
                conv(cin, c[0], 1, stem_kernel),
                conv(c[0], c[1], 2),
                conv(c[1], c[2], 2),
                conv(c[2], head_channels, 1),
            )
            fh, fw = h, w
            for _ in range(2):
                fh, fw = (fh + 1) // 2, (fw + 1) // 2
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(head_channels * fh * fw, 256),
            nn.ReLU(inplace=True),
            nn.Linear(256, 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.unshuffle > 1:
            x = nn.functional.pixel_unshuffle(x, self.unshuffle)
        return self.forward_unshuffled(x)

    def forward_unshuffled(self, x: torch.Tensor) -> torch.Tensor:
        """The network on an input already rearranged by space-to-depth (what the exported ONNX
        takes: the runtime's pre-processing writes that layout, cheaper than the graph's
        transpose in tract)."""
        coords = self.coords.expand(x.shape[0], -1, -1, -1)
        f = self.features(torch.cat([x, coords], dim=1))
        if self.dropout > 0.0:  # skipped at 0, so that the random stream stays as without it
            f = nn.functional.dropout(f, self.dropout, training=self.training)
        return self.head(f) * OUTPUT_SCALE


class Unshuffled(nn.Module):
    """``DlbvsNet`` taking its input after space-to-depth (for the ONNX export)."""

    def __init__(self, net: DlbvsNet):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.forward_unshuffled(x)


class CorrNet(nn.Module):
    """Matching network. One encoder turns the target and the current image into unit-length
    feature maps; every target cell is matched against every current cell (an all-pairs
    correlation, one matrix product) and a softmax over the current cells gives each target
    cell's expected position in the current image: a dense flow field with sub-cell precision,
    and its spread (the match's variance, a confidence). The flow of the target matched against
    itself is subtracted, so the flow is exactly zero where the images agree.

    The labels are then ``y = sum over cells of A(cell) dflow(cell)``, with the 2x2 gains A
    computed per cell by a small convolutional head from the target's features, the cell's
    coordinates, the flow and its spread: a learnt, target-dependent inverse interaction matrix
    (ViSP's L+ e with e the flow). y = 0 exactly when the images agree (as IBVS's s - s* = 0), so
    DLBVS servoes to where the current image matches the target rather than to a network bias;
    the matching does not depend on the target, which lets the network generalise to targets it
    has not seen (the idea of the cost volumes of optical-flow networks)."""

    def __init__(self, height: int, width: int, features: int = 24, unshuffle: int = 8,
                 temperature: float = 20.0, hidden: int = 48):
        super().__init__()
        self.unshuffle = unshuffle
        h, w = height // unshuffle, width // unshuffle
        coords = coord_channels(h, w)
        grid = coords.reshape(2, h * w).t()  # (N, 2), row-major cells
        self.register_buffer("grid_moments", torch.cat([grid, grid * grid], dim=1).contiguous(),
                             persistent=False)
        self.register_buffer("coords", coords, persistent=False)
        self.hw = (h, w)
        self.encoder = nn.Sequential(
            # Patchify: one f x f convolution with stride f (= space-to-depth then 1x1, without
            # the 6-D transpose that took a third of the inference time in onnxruntime).
            nn.Conv2d(3, 32, unshuffle, stride=unshuffle, bias=False), nn.BatchNorm2d(32),
            nn.ReLU(inplace=True),
            conv(32, 32, 1),
            nn.Conv2d(32, features, 3, padding=1),
        )
        self.log_temperature = nn.Parameter(torch.tensor(float(temperature)).log())
        self.flow_scale = float(max(h, w)) / 2.0  # [-1, 1] grid units -> cells
        # dflow (2) + spread (2) + target features + coordinates (2) -> the 2x2 gains per cell.
        self.gains = nn.Sequential(
            conv(2 + 2 + features + 2, hidden, 1),
            conv(hidden, hidden, 1),
            nn.Conv2d(hidden, 4, 1),
        )
        self.gain_scale = 1.0 / (h * w)

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> unit-length features (B, F, h, w)."""
        f = self.encoder(rgb)
        return f / torch.sqrt((f * f).sum(dim=1, keepdim=True) + 1e-6)

    def match(self, ft: torch.Tensor, fc: torch.Tensor) -> torch.Tensor:
        """Expected current position of each target cell and its variance, (B, N, 4) moments."""
        # Each tensor here has one consumer: with a second consumer of the softmax (e.g. a max for
        # the confidence) tract 0.23 ran the graph 4-9x slower (measured with hvs bench dlbvs).
        corr = torch.matmul(ft.flatten(2).transpose(1, 2), fc.flatten(2))  # (B, N, N)
        p = torch.softmax(corr * self.log_temperature.exp(), dim=-1)
        return torch.matmul(p, self.grid_moments)  # E[x], E[y], E[x^2], E[y^2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        h, w = self.hw
        ft, fc = self.encode(x[:, :3]), self.encode(x[:, 3:])
        m, m0 = self.match(ft, fc), self.match(ft, ft)
        dflow = (m[..., :2] - m0[..., :2]) * self.flow_scale          # (B, N, 2), cells
        spread = (m[..., 2:] - m[..., :2] * m[..., :2]) * self.flow_scale
        dense = torch.cat([dflow, spread], dim=-1).transpose(1, 2).reshape(b, 4, h, w)
        coords = self.coords.expand(b, -1, -1, -1)
        a = self.gains(torch.cat([dense, ft, coords], dim=1))          # (B, 4, h, w)
        d = dense[:, :2]
        y1 = (a[:, 0:1] * d[:, 0:1] + a[:, 1:2] * d[:, 1:2]).sum(dim=(2, 3))
        y2 = (a[:, 2:3] * d[:, 0:1] + a[:, 3:4] * d[:, 1:2]).sum(dim=(2, 3))
        return torch.cat([y1, y2], dim=1) * (OUTPUT_SCALE * self.gain_scale)


ARCHS = ("dense", "corr")


def build(arch: str, height: int, width: int, width_mult: int = 1, unshuffle: int = 4,
          stem_channels: int = 64, stem_kernel: int = 3, dropout: float = 0.0,
          deep_channels: int = 96, head_channels: int = 32, patch: int = 1) -> nn.Module:
    """The network named ``arch`` for (height, width) input: "dense" (DlbvsNet, whose first layer
    is ``stem_kernel`` x ``stem_kernel`` with ``stem_channels`` outputs, the third layer's
    ``deep_channels``, the last map's ``head_channels``, ``dropout`` before its head while
    training; ``patch`` > 1: a patch x patch first layer with stride patch instead, then two 3x3
    layers) or "corr" (CorrNet)."""
    if arch == "dense":
        return DlbvsNet(height, width, width_mult, unshuffle, stem_channels, stem_kernel, dropout,
                        deep_channels, head_channels, patch)
    if arch == "corr":
        return CorrNet(height, width, unshuffle=unshuffle)
    raise ValueError(f"unknown network architecture {arch!r} (expected one of {ARCHS})")
