"""Reading ``hvs dataset`` folders (format ``hvs-dataset-v1``, see src/sim/dataset.rs) and the
network pre-processing, which must stay identical to ``src/core/dlbvs.rs::preprocess_into``:
an exact ``f x f`` box average of the RGB8 image (integer sum times 1 / (255 f^2) in float32),
then ``(v - mean) / std`` in float32, CHW, target channels before current channels.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "hvs-dataset-v1"


def box_sums(images: np.ndarray, factor: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, 3, H/f, W/f) uint16 sums of f x f blocks."""
    n, h, w, c = images.shape
    blocks = images.reshape(n, h // factor, factor, w // factor, factor, c)
    sums = blocks.astype(np.uint16).sum(axis=(2, 4), dtype=np.uint16)
    return np.ascontiguousarray(sums.transpose(0, 3, 1, 2))


def normalise(sums: np.ndarray, factor: int, mean: float, std: float) -> np.ndarray:
    """Box sums -> normalised float32, with the same float32 operations as the Rust code."""
    scale = np.float32(1.0) / (np.float32(255.0) * np.float32(factor * factor))
    v = sums.astype(np.float32) * scale
    return (v - np.float32(mean)) / np.float32(std)


def space_to_depth(x: np.ndarray, s: int) -> np.ndarray:
    """(N, C, H, W) -> (N, C s^2, H/s, W/s) in torch's ``pixel_unshuffle`` order (channel
    c s^2 + (y mod s) s + (x mod s)); the layout of a card's ``space_to_depth`` input."""
    n, c, h, w = x.shape
    blocks = x.reshape(n, c, h // s, s, w // s, s).transpose(0, 1, 3, 5, 2, 4)
    return np.ascontiguousarray(blocks.reshape(n, c * s * s, h // s, w // s))


def onnx_input_shape(height_px: int, width_px: int, factor: int, s2d: int = 1) -> list[int]:
    """The ONNX input shape [1, 6 s^2, H/(f s), W/(f s)] for images of ``width_px`` x ``height_px``
    (as ``ModelSpec::input_shape`` in src/core/dlbvs.rs computes it)."""
    return [1, 6 * s2d * s2d, height_px // factor // s2d, width_px // factor // s2d]


def network_input(target_sums: np.ndarray, current_sums: np.ndarray, factor: int, mean: float,
                  std: float, s2d: int = 1) -> np.ndarray:
    """(N, 3, h, w) box sums of the target and the current images -> the (N, 6, h, w) float32
    network input, target channels first (space-to-depth by ``s2d`` when the ONNX takes it so).
    ``network_input(t, t)`` is the (target, target) input of a ``zero_at_target`` reference."""
    t = normalise(target_sums, factor, mean, std)
    c = normalise(current_sums, factor, mean, std)
    return space_to_depth(np.concatenate([t, c], axis=1), s2d)


def preprocess_pair(target_rgb: np.ndarray, current_rgb: np.ndarray, factor: int,
                    mean: float, std: float, s2d: int = 1) -> np.ndarray:
    """Two (H, W, 3) uint8 images -> the (1, 6, H/f, W/f) float32 network input."""
    return network_input(box_sums(target_rgb[None], factor), box_sums(current_rgb[None], factor),
                         factor, mean, std, s2d)


@dataclass
class Dataset:
    """A dataset folder, its images reduced to box sums (uint16) and its sample table."""

    root: Path
    meta: dict
    factor: int
    images: np.ndarray      # (N, 3, h, w) uint16 box sums of the current images
    targets: np.ndarray     # (T, 3, h, w) uint16 box sums of the target images
    target_id: np.ndarray   # (N,) int64
    q_mm: np.ndarray        # (N, 2) float64
    target_q_mm: np.ndarray  # (N, 2) float64
    labels: np.ndarray      # (N, 2) float32
    heldout: np.ndarray     # (N,) bool
    spiral: np.ndarray      # (N,) bool
    occluded: np.ndarray    # (N,) bool: a black rectangle in the current image

    @property
    def label_k_per_m(self) -> float:
        return float(self.meta["config"]["label_k_per_m"])


def load(root: str | Path, factor: int, chunk: int = 512) -> Dataset:
    """Loads a complete dataset folder; images are reduced chunk by chunk to keep memory low."""
    root = Path(root)
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise ValueError(f"{meta_path}: missing; is {root} a dataset made by `hvs dataset`?")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{meta_path}: not JSON ({e})") from e
    if meta.get("format") != FORMAT:
        raise ValueError(f"{root / 'meta.json'}: field `format` = {meta.get('format')!r}, expected {FORMAT!r}")
    if not meta.get("complete"):
        raise ValueError(f"{root / 'meta.json'}: dataset incomplete; rerun `hvs dataset` to resume it")
    h, w, c = meta["height_px"], meta["width_px"], meta["channels"]
    if h % factor or w % factor:
        raise ValueError(f"downsample factor {factor} does not divide {w}x{h}")
    with open(root / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    n = len(rows)
    if n != meta["count"]:
        raise ValueError(f"{root / 'samples.csv'}: {n} rows, meta.json says {meta['count']}")
    t = meta["targets"]
    for name, count in (("images.u8", n), ("targets.u8", t)):
        path = root / name
        want = count * h * w * c
        got = path.stat().st_size if path.is_file() else None
        if got != want:
            raise ValueError(f"{path}: size = {got} bytes, expected {want} ({count} frames of {w}x{h}x{c}; cut short?)")
    frames = np.memmap(root / "images.u8", dtype=np.uint8, mode="r", shape=(n, h, w, c))
    images = np.empty((n, c, h // factor, w // factor), dtype=np.uint16)
    for s in range(0, n, chunk):
        images[s:s + chunk] = box_sums(np.asarray(frames[s:s + chunk]), factor)
    tframes = np.fromfile(root / "targets.u8", dtype=np.uint8).reshape(t, h, w, c)
    col = lambda k, dtype=np.float64: np.array([r[k] for r in rows], dtype=dtype)  # noqa: E731
    return Dataset(
        root=root,
        meta=meta,
        factor=factor,
        images=images,
        targets=box_sums(tframes, factor),
        target_id=col("target_id", np.int64),
        q_mm=np.stack([col("q1_mm"), col("q2_mm")], axis=1),
        target_q_mm=np.stack([col("target_q1_mm"), col("target_q2_mm")], axis=1),
        labels=np.stack([col("label1"), col("label2")], axis=1).astype(np.float32),
        heldout=np.array([r["split"] == "heldout" for r in rows]),
        spiral=np.array([r["set"] == "spiral" for r in rows]),
        occluded=col("occluder_w_px", np.int64) > 0,
    )


def raw_pair(ds: Dataset, index: int) -> tuple[np.ndarray, np.ndarray]:
    """The original (H, W, 3) uint8 target and current images of one sample."""
    m = ds.meta
    h, w, c = m["height_px"], m["width_px"], m["channels"]
    frames = np.memmap(ds.root / "images.u8", dtype=np.uint8, mode="r", shape=(m["count"], h, w, c))
    tframes = np.memmap(ds.root / "targets.u8", dtype=np.uint8, mode="r", shape=(m["targets"], h, w, c))
    return np.array(tframes[ds.target_id[index]]), np.array(frames[index])
