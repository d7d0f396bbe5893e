"""Held-out errors of the DLBVS network, in label units (the paper's MSE) and in millimetres of
tendon displacement (DESIGN.md: label MSE alone hides mm errors)."""

from __future__ import annotations

import numpy as np

#: Distance bands |q - q*| (mm) for the per-distance figures (0-0.5 lies inside 0-2: the last
#: half millimetre is what the servo loop ends on).
BANDS_MM = [(0.0, 0.5), (0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0)]


def to_mm(labels: np.ndarray, k_per_m: float) -> np.ndarray:
    """Mapped labels -> tendon error q - q* in mm (atanh, clipped inside (-1, 1))."""
    return np.arctanh(np.clip(labels.astype(np.float64), -0.999999, 0.999999)) / k_per_m * 1e3


def summary(pred: np.ndarray, labels: np.ndarray, error_mm: np.ndarray, k_per_m: float) -> dict:
    """Metrics of one subset. ``error_mm`` is the true q - q* of each sample."""
    if len(pred) == 0:
        return {"count": 0}
    err = to_mm(pred, k_per_m) - to_mm(labels, k_per_m)
    dist = np.linalg.norm(error_mm, axis=1)
    out = {
        "count": int(len(pred)),
        "label_mse": float(np.mean((pred.astype(np.float64) - labels) ** 2)),
        "rms_mm": float(np.sqrt(np.mean(np.sum(err ** 2, axis=1) / 2))),
        "max_mm": float(np.max(np.abs(err))),
        "quadrants": {},
        "bands": {},
    }
    quadrant = (error_mm[:, 0] < 0).astype(int) + 2 * (error_mm[:, 1] < 0).astype(int)
    names = ["q1>=q1*,q2>=q2*", "q1<q1*,q2>=q2*", "q1>=q1*,q2<q2*", "q1<q1*,q2<q2*"]
    for qi, name in enumerate(names):
        m = quadrant == qi
        if m.any():
            out["quadrants"][name] = {
                "count": int(m.sum()),
                "label_mse": float(np.mean((pred[m].astype(np.float64) - labels[m]) ** 2)),
                "rms_mm": float(np.sqrt(np.mean(np.sum(err[m] ** 2, axis=1) / 2))),
            }
    for lo, hi in BANDS_MM:
        m = (dist >= lo) & (dist < hi) if lo > 0 else dist <= hi
        if m.any():
            out["bands"][f"{lo:g}-{hi:g} mm"] = {
                "count": int(m.sum()),
                "label_mse": float(np.mean((pred[m].astype(np.float64) - labels[m]) ** 2)),
                "rms_mm": float(np.sqrt(np.mean(np.sum(err[m] ** 2, axis=1) / 2))),
            }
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
