"""Control graphs for the tract / onnxruntime inference ratio of ``hvs bench dlbvs``.

    python -m hvs_tools.kernel_control --card ../models/dlbvs.json --out DIR

Writes ONNX graphs that take the committed model's input (its card's shape) and give its (1, 2)
output, each with a model card beside it so that ``hvs bench dlbvs --card DIR/NAME.json`` times
it exactly as it times the model (interleaved run by run, one thread each):

- ``stem``: the strided network's first layer alone (the committed model until 2026-12-21: a 1x1
  conv on the 28 x 28 space-to-depth map and the two coordinate channels), then a global mean
  and a 2-output linear layer;
- ``stem-conv2``: its first two layers (the second a 3x3 stride-2 conv), then the same reduction;
- ``gemm``: one square 512 x 512 matrix product on the input seen as a 147 x 512 matrix, then the
  same reduction: both libraries' matrix-product kernels on a shape either should run at its best.
- ``strided-net``: that strided network whole (``--stem-kernel 1 --stem-channels 64``: layers on
  the 28 x 28 and 14 x 14 maps), against the committed patch-embedding network (a 4x4 stride-4
  first layer, then two 3x3 layers on the 7x7 map, the same head).

If the ratio on the layers is the strided network's ratio while the matrix product runs at parity,
the gap lies in how the library runs those convolution shapes, not in its matrix-product kernel;
the committed network shows whether other layer shapes close it (measured: they do). Weights are
seeded random numbers: timing does not depend on them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch import nn

from .data import onnx_input_shape
from .model import Unshuffled, build, coord_channels

OPSET = 17
GEMM_SIDE = 512


class Reduce(nn.Module):
    """(B, C, h, w) -> (B, 2): global mean and a linear layer (cheap next to the layers timed)."""

    def __init__(self, channels: int):
        super().__init__()
        self.fc = nn.Linear(channels, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(x.mean(dim=(2, 3)))


class Layers(nn.Module):
    """The strided network's first ``n`` layers (conv + ReLU; batch-norm folds into the conv on export)
    on the space-to-depth input with its coordinate channels."""

    def __init__(self, channels: int, height: int, width: int, n: int, stem_out: int = 64):
        super().__init__()
        self.register_buffer("coords", coord_channels(height, width), persistent=False)
        layers: list[nn.Module] = [nn.Conv2d(channels + 2, stem_out, 1), nn.ReLU()]
        if n >= 2:
            layers += [nn.Conv2d(stem_out, 64, 3, stride=2, padding=1), nn.ReLU()]
        self.layers = nn.Sequential(*layers)
        self.reduce = Reduce(layers[-2].out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.reduce(self.layers(torch.cat([x, self.coords], dim=1)))


class Gemm(nn.Module):
    """One (elements / 512) x 512 x 512 matrix product on the flattened input."""

    def __init__(self, elements: int):
        super().__init__()
        if elements % GEMM_SIDE:
            raise ValueError(f"input of {elements} elements is not a multiple of {GEMM_SIDE}")
        self.rows = elements // GEMM_SIDE
        self.weight = nn.Parameter(torch.randn(GEMM_SIDE, GEMM_SIDE) / GEMM_SIDE ** 0.5)
        self.fc = nn.Linear(GEMM_SIDE, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = torch.matmul(x.reshape(self.rows, GEMM_SIDE), self.weight)
        return self.fc(m.mean(dim=0, keepdim=True))


def input_shape(card: dict) -> list[int]:
    """The ONNX input shape of ``card``."""
    return onnx_input_shape(card["image_height_px"], card["image_width_px"], card["downsample"],
                            card.get("space_to_depth", 1))


def graphs(shape: list[int], space_to_depth: int) -> dict[str, nn.Module]:
    _, c, h, w = shape
    s = space_to_depth
    return {
        "stem": Layers(c, h, w, 1),
        "stem-conv2": Layers(c, h, w, 2),
        "gemm": Gemm(c * h * w),
        "strided-net": Unshuffled(build("dense", h * s, w * s, unshuffle=s, stem_channels=64,
                                        stem_kernel=1)),
    }


def write(card_path: Path, out: Path, seed: int = 1) -> list[Path]:
    """Writes every control graph and its card into ``out``; returns the cards' paths."""
    card = json.loads(card_path.read_text())
    shape = input_shape(card)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    cards = []
    for name, net in graphs(shape, card.get("space_to_depth", 1)).items():
        net.eval()
        onnx = out / f"{name}.onnx"
        torch.onnx.export(net, torch.zeros(shape), str(onnx), opset_version=OPSET,
                          input_names=["input"], output_names=["labels"], dynamo=False)
        control = {k: v for k, v in card.items() if k != "reference"}
        control["onnx"] = onnx.name
        control["zero_at_target"] = False
        path = out / f"{name}.json"
        path.write_text(json.dumps(control, indent=2) + "\n")
        cards.append(path)
    return cards


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--card", type=Path, default=Path("../models/dlbvs.json"))
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    for path in write(args.card, args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
