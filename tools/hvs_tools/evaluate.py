"""Held-out errors of the DLBVS network, in label units (the paper's MSE) and in millimetres of
tendon displacement (DESIGN.md: label MSE alone hides mm errors).

    python -m hvs_tools.evaluate --card ../models/dlbvs.json --data DATA [--json OUT]

evaluates an exported model (its ONNX through onnxruntime) on a dataset's held-out samples and
prints the model card's held-out lines.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable

import numpy as np

#: Distance bands |q - q*| (mm) for the per-distance figures (0-0.5 lies inside 0-2: the last
#: half millimetre is what the servo loop ends on).
BANDS_MM = [(0.0, 0.5), (0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0)]


LABEL_CLIP = 0.999999  # |label| kept inside (-1, 1) before atanh


def to_mm(labels: np.ndarray, k_per_m: float) -> np.ndarray:
    """Mapped labels -> tendon error q - q* in mm (atanh, clipped inside (-1, 1))."""
    return np.arctanh(np.clip(labels.astype(np.float64), -LABEL_CLIP, LABEL_CLIP)) / k_per_m * 1e3


def summary(pred: np.ndarray, labels: np.ndarray, error_mm: np.ndarray, k_per_m: float,
            occluded: np.ndarray | None = None) -> dict:
    """Metrics of one subset. ``error_mm`` is the true q - q* of each sample; with ``occluded``
    (one flag per sample: the current image has an occluder) each distance band also reports its
    clear and its occluded samples apart (near the target the occluded ones are the tail)."""
    if len(pred) == 0:
        return {"count": 0}
    err = to_mm(pred, k_per_m) - to_mm(labels, k_per_m)
    dist = np.linalg.norm(error_mm, axis=1)

    def subset(m: np.ndarray) -> dict:
        return {
            "count": int(m.sum()),
            "label_mse": float(np.mean((pred[m].astype(np.float64) - labels[m]) ** 2)),
            "rms_mm": float(np.sqrt(np.mean(np.sum(err[m] ** 2, axis=1) / 2))),
        }

    out = {
        **subset(np.ones(len(pred), dtype=bool)),
        "max_mm": float(np.max(np.abs(err))),
        "quadrants": {},
        "bands": {},
    }
    quadrant = (error_mm[:, 0] < 0).astype(int) + 2 * (error_mm[:, 1] < 0).astype(int)
    names = ["q1>=q1*,q2>=q2*", "q1<q1*,q2>=q2*", "q1>=q1*,q2<q2*", "q1<q1*,q2<q2*"]
    for qi, name in enumerate(names):
        m = quadrant == qi
        if m.any():
            out["quadrants"][name] = subset(m)
    for lo, hi in BANDS_MM:
        m = (dist >= lo) & (dist < hi) if lo > 0 else dist <= hi
        if m.any():
            band = out["bands"][f"{lo:g}-{hi:g} mm"] = subset(m)
            if occluded is not None:
                for key, part in (("clear", m & ~occluded), ("occluded", m & occluded)):
                    if part.any():
                        band[key] = subset(part)
    return out


def target_bias(pred_at_target: np.ndarray, k_per_m: float) -> dict:
    """The network's answer at q = q* (current image = target image), one row per target: the
    error DLBVS servoes to. Mean and max of |bias| over targets and tendons, in mm."""
    if len(pred_at_target) == 0:
        return {"targets": 0}
    bias = np.abs(to_mm(pred_at_target, k_per_m))
    return {
        "targets": int(len(bias)),
        "mean_abs_mm": float(np.mean(bias)),
        "max_abs_mm": float(np.max(bias)),
    }


def heldout_report(ds, predict_pairs: Callable[[np.ndarray], np.ndarray],
                   predict_targets: Callable[[np.ndarray], np.ndarray]) -> dict:
    """Held-out metrics overall, for the fixed-target spiral and for the held-out targets, with
    each set's bias at q = q*. ``predict_pairs(idx)`` answers for samples, ``predict_targets(ids)``
    for (target image, the same image) of target ids."""
    k = ds.label_k_per_m
    report = {}
    for name, mask in [("all", ds.heldout), ("fixed_target", ds.heldout & ds.spiral),
                       ("conditioned", ds.heldout & ~ds.spiral)]:
        idx = np.where(mask)[0]
        report[name] = summary(predict_pairs(idx), ds.labels[idx], ds.q_mm[idx] - ds.target_q_mm[idx], k,
                               ds.occluded[idx])
        report[name]["bias_at_target"] = target_bias(predict_targets(np.unique(ds.target_id[idx])), k)
    return report


def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort

    from . import data, export

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--card", required=True, help="the model's JSON card (names its ONNX file)")
    p.add_argument("--data", required=True, help="an hvs dataset folder")
    p.add_argument("--json", help="write the report here too")
    args = p.parse_args(argv)
    card_path = Path(args.card)
    card = json.loads(card_path.read_text())
    ds = data.load(args.data, card["downsample"])
    sess = ort.InferenceSession(str(card_path.parent / card["onnx"]), providers=["CPUExecutionProvider"])
    mean, std = card["mean"], card["std"]

    s2d = int(card.get("space_to_depth", 1))

    def run(target: np.ndarray, current: np.ndarray) -> np.ndarray:
        x = data.network_input(target, current, ds.factor, mean, std, s2d)
        return sess.run(None, {"input": x})[0]

    # A zero_at_target model's estimate is taken relative to its output for (target, target),
    # which is run once per target.
    zero = bool(card.get("zero_at_target", False))
    at_target: dict[int, np.ndarray] = {}

    def raw_at_target(t: int) -> np.ndarray:
        if t not in at_target:
            at_target[t] = run(ds.targets[t:t + 1], ds.targets[t:t + 1])
        return at_target[t]

    def reference(t: int) -> np.ndarray:
        return raw_at_target(t) if zero else np.zeros((1, 2), np.float32)

    def pairs(idx: np.ndarray) -> np.ndarray:
        out = [run(ds.targets[ds.target_id[i:i + 1]], ds.images[i:i + 1]) - reference(int(ds.target_id[i]))
               for i in idx]
        return np.concatenate(out) if out else np.zeros((0, 2), np.float32)

    def targets(ids: np.ndarray) -> np.ndarray:
        out = [raw_at_target(int(t)) - reference(int(t)) for t in ids]
        return np.concatenate(out) if out else np.zeros((0, 2), np.float32)

    report = heldout_report(ds, pairs, targets)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    for name, title in [("all", "all held-out samples"), ("fixed_target", "fixed target q* = 0 (spiral)"),
                        ("conditioned", "held-out random targets")]:
        print("\n".join(export.fmt_block(title, report[name])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
