"""Train the DLBVS network on an ``hvs dataset`` folder (CPU, fixed seeds).

    python -m hvs_tools.train --data DATA --out OUT [--epochs 30] [--seed 0]

MSE on the mapped labels (by default weighted towards small displacements, ``weighted_mse``),
Adam, batch 32 (paper Sec. 2.2.4); a one-cycle learning-rate schedule (peak ``--lr``) instead of
the paper's constant 1e-4, because the network is trained from scratch. Writes ``OUT/model.pt``, ``OUT/metrics.json`` (per-epoch history and the final
held-out figures) and ``OUT/curves.png``.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import augment, data, evaluate
from . import model as networks


def set_seeds(seed: int, threads: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def forward_pairs(model: torch.nn.Module, ds: data.Dataset, target_sums: np.ndarray,
                  current_sums: np.ndarray, target_keys: np.ndarray, mean: float, std: float,
                  zero_at_target: bool) -> torch.Tensor:
    """The labels the network gives for (target, current) box sums. With ``zero_at_target`` the
    network's answer for (target, target) is subtracted (the runtime computes it once per
    target, see ``src/core/dlbvs.rs``), so the estimate is exactly zero where the images agree.
    The (target, target) pairs of the batch's distinct targets (``target_keys``) run in the same
    batch, so that batch-norm sees both kinds of input together."""
    x = torch.from_numpy(data.network_input(target_sums, current_sums, ds.factor, mean, std))
    if not zero_at_target:
        return model(x)
    _, first, inverse = np.unique(target_keys, return_index=True, return_inverse=True)
    tt = data.network_input(target_sums[first], target_sums[first], ds.factor, mean, std)
    out = model(torch.cat([x, torch.from_numpy(tt)], dim=0))
    return out[:len(x)] - out[len(x):][torch.from_numpy(inverse.reshape(-1))]


def batch_forward(model: torch.nn.Module, ds: data.Dataset, idx: np.ndarray, mean: float,
                  std: float, zero_at_target: bool) -> torch.Tensor:
    """The labels the network gives for samples ``idx`` (their own target images)."""
    tid = ds.target_id[idx]
    return forward_pairs(model, ds, ds.targets[tid], ds.images[idx], tid, mean, std, zero_at_target)


class ViewPairs:
    """Extra training pairs made of two training views: a view without an occluder serves as the
    target image of another view within ``radius_mm`` (|dq|inf) of it, labelled
    tanh(k (q_current - q_view)). Every training position becomes a target, so the network sees
    many more targets near which to be precise than the dataset's target images (their lighting
    is random, as the current image's)."""

    def __init__(self, ds: data.Dataset, train_idx: np.ndarray, radius_mm: float, seed: int):
        self.ds, self.radius_mm = ds, radius_mm
        self.rng = np.random.default_rng(seed)
        self.targets = train_idx[~ds.occluded[train_idx]]
        order = np.argsort(ds.q_mm[train_idx, 0], kind="stable")
        self.by_q1 = train_idx[order]
        self.q1_sorted = ds.q_mm[self.by_q1, 0]

    def draw(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` pairs: target view indices, current view indices, labels."""
        ds, r = self.ds, self.radius_mm
        if n == 0:  # no draw: the generator's stream stays as it was
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        t = self.rng.choice(self.targets, size=n)
        c = np.empty(n, dtype=np.int64)
        for k, i in enumerate(t):
            q = ds.q_mm[i]
            lo, hi = np.searchsorted(self.q1_sorted, [q[0] - r, q[0] + r], side="left")
            window = self.by_q1[lo:hi]
            near = window[np.abs(ds.q_mm[window, 1] - q[1]) <= r]
            c[k] = near[self.rng.integers(len(near))]
        dq_m = (ds.q_mm[c] - ds.q_mm[t]) * 1e-3
        return t, c, np.tanh(ds.label_k_per_m * dq_m).astype(np.float32)


class WeightAverage:
    """An exponential moving average of the model's weights and batch-norm statistics, updated
    after every optimiser step (``decay`` per step; the first steps use min(decay, (1 + n) /
    (10 + n)) so that the average is not anchored to the random initialisation). The averaged
    weights are a lower-variance estimate of the trained network, at no cost at inference."""

    def __init__(self, model: torch.nn.Module, decay: float):
        import copy
        self.decay, self.updates = decay, 0
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for avg, cur in zip(self.model.state_dict().values(), model.state_dict().values()):
            if avg.dtype.is_floating_point:
                avg.mul_(d).add_(cur.detach(), alpha=1.0 - d)
            else:
                avg.copy_(cur)


def weighted_mse(pred: torch.Tensor, y: torch.Tensor, k_per_m: float, near_mm: float) -> torch.Tensor:
    """MSE on the mapped labels; with ``near_mm`` > 0 each pair weighs 1 / (1 + |dq|inf / near_mm)
    (weights normalised to mean 1), dq the label's displacement in mm."""
    if near_mm <= 0.0:
        return torch.nn.functional.mse_loss(pred, y)
    # evaluate.to_mm on the batch's tensor (float32, so that the weights stay in the graph's dtype)
    clip = evaluate.LABEL_CLIP
    dq_mm = torch.atanh(y.clamp(-clip, clip)).abs().amax(dim=1) / k_per_m * 1e3
    w = 1.0 / (1.0 + dq_mm / near_mm)
    return ((pred - y) ** 2).mean(dim=1).mul(w).sum() / w.sum()


@torch.no_grad()
def predict(model: torch.nn.Module, ds: data.Dataset, idx: np.ndarray, mean: float, std: float,
            zero_at_target: bool = False, batch: int = 128) -> np.ndarray:
    model.eval()
    out = [batch_forward(model, ds, idx[s:s + batch], mean, std, zero_at_target).numpy()
           for s in range(0, len(idx), batch)]
    return np.concatenate(out) if out else np.zeros((0, 2), np.float32)


def heldout_report(model, ds, mean, std, zero_at_target: bool = False) -> dict:
    """Held-out metrics of the torch model (see ``evaluate.heldout_report``)."""
    return evaluate.heldout_report(
        ds,
        lambda idx: predict(model, ds, idx, mean, std, zero_at_target),
        lambda targets: predict_at_targets(model, ds, targets, mean, std, zero_at_target),
    )


@torch.no_grad()
def predict_at_targets(model: torch.nn.Module, ds: data.Dataset, targets: np.ndarray, mean: float,
                       std: float, zero_at_target: bool = False) -> np.ndarray:
    """The estimate for (target image, the same image) of each target id: the network's
    output, or zero by construction with ``zero_at_target``."""
    model.eval()
    if len(targets) == 0 or zero_at_target:
        return np.zeros((len(targets), 2), np.float32)
    t = ds.targets[targets]
    return model(torch.from_numpy(data.network_input(t, t, ds.factor, mean, std))).numpy()


def plot_curves(history: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].semilogy(ep, [h["train_mse"] for h in history], label="train")
    ax[0].semilogy(ep, [h["heldout_mse"] for h in history], label="held-out")
    ax[0].axhline(3.9e-4, color="k", lw=0.8, ls="--", label="paper 3.9e-4")
    ax[0].set_xlabel("epoch"), ax[0].set_ylabel("label MSE"), ax[0].legend()
    ax[1].plot(ep, [h["heldout_rms_mm"] for h in history], label="held-out RMS")
    ax[1].axhline(0.5, color="k", lw=0.8, ls="--", label="0.5 mm")
    ax[1].set_xlabel("epoch"), ax[1].set_ylabel("tendon error RMS (mm)"), ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="hvs dataset folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate of the one-cycle schedule")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--downsample", type=int, default=2, help="box-average factor before the network")
    p.add_argument("--mean", type=float, default=0.5)
    p.add_argument("--std", type=float, default=0.25)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--width-mult", type=int, default=1)
    p.add_argument("--arch", choices=networks.ARCHS, default="dense",
                   help="network: dense (early fusion) or corr (feature matching, see model.py)")
    p.add_argument("--unshuffle", type=int, default=4, help="space-to-depth factor of the input")
    p.add_argument("--stem-channels", type=int, default=64, help="dense: outputs of the first layer")
    p.add_argument("--stem-kernel", type=int, default=1, help="dense: kernel size of the first layer")
    p.add_argument("--patch", type=int, default=1,
                   help="dense: > 1 makes the first layer a patch x patch conv with stride patch "
                        "(a patch embedding) followed by two 3x3 layers (1: the strided network)")
    p.add_argument("--zero-at-target", action=argparse.BooleanOptionalAction, default=True,
                   help="train (and export) net(target, current) - net(target, target): zero "
                        "exactly where the images agree")
    p.add_argument("--view-pairs", type=int, default=16,
                   help="extra pairs per batch of two training views, one as the target (ViewPairs)")
    p.add_argument("--view-pair-radius-mm", type=float, default=2.5,
                   help="the view pairs' largest |q_current - q_target|inf")
    p.add_argument("--near-weight-mm", type=float, default=1.0,
                   help="weight each pair's squared error by 1 / (1 + |dq|inf / this): the loss "
                        "leans towards small displacements (0: plain MSE)")
    p.add_argument("--occlude", type=float, default=0.9,
                   help="probability of a fresh occluder on each clear training current image "
                        "(augment.Occluders; 0: none drawn)")
    p.add_argument("--deep-channels", type=int, default=96, help="dense: outputs of the third layer")
    p.add_argument("--head-channels", type=int, default=32,
                   help="dense: channels of the last (7x7) map, flattened into the head")
    p.add_argument("--dropout", type=float, default=0.0,
                   help="dense: dropout probability on the last feature map while training (0: none)")
    p.add_argument("--weight-average", type=float, default=0.0,
                   help="decay per step of an exponential moving average of the weights, which is "
                        "evaluated and saved instead of the last weights (WeightAverage; 0: off)")
    args = p.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    set_seeds(args.seed, args.threads)
    t0 = time.time()
    ds = data.load(args.data, args.downsample)
    _, _, h, w = ds.images.shape
    train_idx = np.where(~ds.heldout)[0]
    print(f"data {args.data}: {len(ds.labels)} samples ({len(train_idx)} train, "
          f"{int(ds.heldout.sum())} held out), input 6x{h}x{w}, loaded in {time.time() - t0:.1f} s",
          flush=True)

    model = networks.build(args.arch, h, w, args.width_mult, args.unshuffle, args.stem_channels,
                           args.stem_kernel, args.dropout, args.deep_channels, args.head_channels,
                           args.patch)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    steps = max(1, (len(train_idx) + args.batch - 1) // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.epochs * steps)
    rng = np.random.default_rng(args.seed)
    labels = torch.from_numpy(ds.labels)
    pairs = ViewPairs(ds, train_idx, args.view_pair_radius_mm, args.seed + 1)
    occluders = augment.Occluders(ds.meta, ds.factor, args.occlude, args.seed + 2)
    average = WeightAverage(model, args.weight_average) if args.weight_average > 0 else None
    history = []
    t_train = time.time()
    for epoch in range(1, args.epochs + 1):
        model.train()
        order = rng.permutation(train_idx)
        total, seen = 0.0, 0
        for s in range(0, len(order), args.batch):
            idx = order[s:s + args.batch]
            y = labels[idx]
            pt, pc, py = pairs.draw(args.view_pairs)
            tid = ds.target_id[idx]
            current = occluders.apply(np.concatenate([ds.images[idx], ds.images[pc]]),
                                      np.concatenate([ds.occluded[idx], ds.occluded[pc]]))
            pred = forward_pairs(
                model, ds, np.concatenate([ds.targets[tid], ds.images[pt]]), current,
                np.concatenate([tid, len(ds.targets) + pt]), args.mean, args.std,
                args.zero_at_target)
            y = torch.cat([y, torch.from_numpy(py)])
            loss = weighted_mse(pred, y, ds.label_k_per_m, args.near_weight_mm)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            if average is not None:
                average.update(model)
            total += float(loss) * len(idx)
            seen += len(idx)
            if sys.stdout.isatty():
                print(f"\repoch {epoch}/{args.epochs} [{seen}/{len(order)}] loss {total / seen:.3e}",
                      end="", flush=True)
        trained = model if average is None else average.model
        rep = heldout_report(trained, ds, args.mean, args.std, args.zero_at_target)["all"]
        history.append({"epoch": epoch, "train_mse": total / max(seen, 1),
                        "heldout_mse": rep.get("label_mse", float("nan")),
                        "heldout_rms_mm": rep.get("rms_mm", float("nan")),
                        "elapsed_s": time.time() - t_train})
        print(f"\repoch {epoch}/{args.epochs}: train MSE {history[-1]['train_mse']:.3e}, held-out MSE "
              f"{history[-1]['heldout_mse']:.3e}, RMS {history[-1]['heldout_rms_mm']:.3f} mm "
              f"({history[-1]['elapsed_s']:.0f} s)", flush=True)

    model = model if average is None else average.model
    torch.save({"state_dict": model.state_dict(), "height": h, "width": w,
                "width_mult": args.width_mult, "unshuffle": model.unshuffle,
                "arch": args.arch, "zero_at_target": args.zero_at_target,
                "stem_channels": args.stem_channels, "stem_kernel": args.stem_kernel,
                "deep_channels": args.deep_channels, "head_channels": args.head_channels,
                "patch": args.patch}, out / "model.pt")
    metrics = {
        "data": str(args.data),
        "dataset_meta": ds.meta,
        "args": vars(args),
        "train_wall_time_s": time.time() - t_train,
        "parameters": sum(p.numel() for p in model.parameters()),
        "history": history,
        "heldout": heldout_report(model, ds, args.mean, args.std, args.zero_at_target),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    plot_curves(history, out / "curves.png")
    print(f"wrote {out / 'model.pt'}, {out / 'metrics.json'}, {out / 'curves.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
