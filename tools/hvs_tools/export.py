"""Export a trained DLBVS network to ONNX with its model card and parity references.

    python -m hvs_tools.export --train OUT --data DATA --models ../models [--name dlbvs]

Writes ``NAME.onnx`` (opset 17, legacy exporter), ``NAME.json`` (the machine-readable card that
``src/io/model.rs`` reads), ``NAME.md`` (the model card) and ``NAME-reference/`` (a few held-out
image pairs as PNG, the torch and onnxruntime outputs on them, and one pre-processed input tensor
as raw little-endian float32 to prove the Rust pre-processing identical).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from . import ablation, data
from . import model as networks

OPSET = 17
REFERENCE_PAIRS = 4


def load_trained(train_dir: Path) -> tuple[torch.nn.Module, dict]:
    ckpt = torch.load(train_dir / "model.pt", map_location="cpu", weights_only=True)
    model = networks.build(ckpt.get("arch", "dense"), ckpt["height"], ckpt["width"],
                           ckpt["width_mult"], ckpt.get("unshuffle", 4),
                           ckpt.get("stem_channels", 64), ckpt.get("stem_kernel", 3),
                           deep_channels=ckpt.get("deep_channels", 96),
                           head_channels=ckpt.get("head_channels", 32),
                           patch=ckpt.get("patch", 1))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    metrics = json.loads((train_dir / "metrics.json").read_text())
    return model, metrics


def save_png(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(rgb, mode="RGB").save(path)


def fmt_block(name: str, r: dict) -> list[str]:
    if not r.get("count"):
        return [f"- {name}: no held-out samples"]
    lines = [f"- **{name}** ({r['count']} samples): label MSE {r['label_mse']:.3e}, "
             f"RMS {r['rms_mm']:.3f} mm, max {r['max_mm']:.3f} mm"]
    for key in ("quadrants", "bands"):
        for k, v in r.get(key, {}).items():
            parts = [f"{part} {v[part]['count']}, RMS {v[part]['rms_mm']:.3f} mm"
                     for part in ("clear", "occluded") if part in v]
            tail = f" (current image {'; '.join(parts)})" if parts else ""
            lines.append(f"  - {k}: {v['count']} samples, MSE {v['label_mse']:.3e}, RMS {v['rms_mm']:.3f} mm{tail}")
    b = r.get("bias_at_target", {})
    if b.get("targets"):
        lines.append(f"  - bias at q = q* (current image = target image), {b['targets']} target(s): "
                     f"mean |bias| {b['mean_abs_mm']:.3f} mm, max {b['max_abs_mm']:.3f} mm")
    return lines


def conv_layers(kernel: int, channels: int, patch: int) -> str:
    """The card's words for ``model.build``'s convolutions: a patch embedding, a 1x1 (or k x k)
    stem, or four 3x3 layers."""
    if patch > 1:
        return (f"a {patch}x{patch} conv with stride {patch} and {channels} outputs (a patch "
                f"embedding of the space-to-depth map) and two 3x3 conv layers, each with "
                f"batch-norm + ReLU")
    if kernel == 3:
        return f"four 3x3 conv + batch-norm + ReLU layers (the first with {channels} outputs)"
    return (f"a {kernel}x{kernel} conv with {channels} outputs (per cell of the space-to-depth map) "
            f"and three 3x3 conv layers, each with batch-norm + ReLU")


def camera_sentence(camera):
    """The camera the training images came through, as the card's `camera` records it."""
    if camera is None:
        return "Camera: not recorded (a dataset made before datasets recorded their camera)."
    return (f"Camera (card field `camera`; hvs warns when another camera loads this network): "
            f"{camera['width_px']}x{camera['height_px']} px, fx {camera['fx_px']:.4f}, fy {camera['fy_px']:.4f}, "
            f"cx {camera['cx_px']:.4f}, cy {camera['cy_px']:.4f} px (hvs's convention), distortion "
            f"{camera['distortion']} {camera['coefficients']}.")


def architecture(a: dict, parameters: int) -> str:
    """One sentence on the network (``model.build``'s names) from the training arguments ``a``."""
    if a.get("arch", "dense") == "corr":
        return (f"Matching network trained from scratch ({parameters} parameters): a shared patch "
                f"encoder, all-pairs feature correlation with a softmax flow and its spread, a "
                f"per-cell learnt gain on the flow (see `tools/hvs_tools/model.py`).")
    layers = conv_layers(a.get("stem_kernel", 3), a.get("stem_channels", 64), a.get("patch", 1))
    deep, head = a.get("deep_channels", 96), a.get("head_channels", 32)
    widths = "" if (deep, head) == (96, 32) else f" (third layer {deep} outputs, last map {head} channels)"
    return (f"Compact CNN trained from scratch ({parameters} parameters): space-to-depth by "
            f"{a.get('unshuffle', 4)}, coordinate channels (CoordConv), {layers}{widths}, flattened "
            f"7x7 map, two linear layers.")


def view_pairs(a: dict) -> str:
    """The training sentence on ``train.ViewPairs``, if used."""
    n = a.get("view_pairs", 0)
    if not n:
        return ""
    return (f"Each batch also holds {n} view pairs: a training view without an occluder as the "
            f"target image of another training view within {a['view_pair_radius_mm']} mm of it, so "
            f"every training position serves as a target. ")


def loss_sentence(a: dict) -> str:
    """The training sentence's start: the loss (``train.weighted_mse``) and ``augment.Occluders``."""
    d, p = a.get("near_weight_mm", 0.0), a.get("occlude", 0.0)
    weight = (f"each squared error weighted by 1 / (1 + abs(dq)inf / {d} mm) (normalised to mean 1: "
              f"the loss leans towards small displacements), " if d else "")
    occ = (f"a fresh dataset-style occluder on {p:.0%} of the clear training images, drawn anew "
           f"each batch, " if p else "")
    return "Trained with MSE on the mapped labels, " + weight + occ


def ablation_section(path: Path) -> list[str]:
    """The card's ablation table from ``NAME-ablation.json`` (``hvs_tools.ablation``), if any."""
    if not path.is_file():
        return []
    return ablation.section(json.loads(path.read_text())["rows"])


def notes_section(path: Path) -> list[str]:
    """Hand-written notes kept beside the card (``NAME-notes.md``), so a re-export keeps them."""
    if not path.is_file():
        return []
    return ["## Notes", "", path.read_text().strip(), ""]


def train_command(a: dict) -> str:
    """The exact training command that made the model (its recorded arguments)."""
    flag = lambda k: f"--{k.replace('_', '-')}"  # noqa: E731
    opts = " ".join(flag(k) if v is True else f"--no-{flag(k)[2:]}" if v is False else f"{flag(k)} {v}"
                    for k, v in a.items() if k not in ("data", "out"))
    return f"python3 -m hvs_tools.train --data DATA --out OUT {opts}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train", required=True, help="training output folder (model.pt, metrics.json)")
    p.add_argument("--data", required=True, help="the dataset it was trained on (for references)")
    p.add_argument("--models", required=True, help="output folder (the repository's models/)")
    p.add_argument("--name", default="dlbvs")
    p.add_argument("--retrain-command", default="bash tools/train-dlbvs.sh")
    args = p.parse_args(argv)

    train_dir, models = Path(args.train), Path(args.models)
    models.mkdir(parents=True, exist_ok=True)
    model, metrics = load_trained(train_dir)
    a = metrics["args"]
    meta = metrics["dataset_meta"]
    factor, mean, std = a["downsample"], a["mean"], a["std"]
    zero = bool(a.get("zero_at_target", False))
    h, w = meta["height_px"] // factor, meta["width_px"] // factor
    onnx_path = models / f"{args.name}.onnx"
    # The dense network's space-to-depth moves to the runtime's pre-processing (card field
    # `space_to_depth`): tract runs the graph's 6-D transpose slowly.
    s2d = model.unshuffle if isinstance(model, networks.DlbvsNet) else 1
    graph = (networks.Unshuffled(model) if s2d > 1 else model).eval()
    shape = data.onnx_input_shape(meta["height_px"], meta["width_px"], factor, s2d)
    torch.onnx.export(graph, torch.zeros(*shape), str(onnx_path), opset_version=OPSET,
                      input_names=["input"], output_names=["label"], dynamo=False)

    # References: held-out pairs, torch and onnxruntime outputs, one pre-processed tensor.
    import onnxruntime as ort

    ds = data.load(args.data, factor)
    ref_dir = models / f"{args.name}-reference"
    ref_dir.mkdir(exist_ok=True)
    held = np.where(ds.heldout)[0]
    pick = held[np.linspace(0, len(held) - 1, REFERENCE_PAIRS).astype(int)] if len(held) else []
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    pairs = []
    for j, i in enumerate(pick):
        target, current = data.raw_pair(ds, int(i))
        x = data.preprocess_pair(target, current, factor, mean, std)
        # A zero_at_target model's estimate is relative to its output for (target, target).
        xt = data.preprocess_pair(target, target, factor, mean, std)
        with torch.no_grad():
            out_torch = model(torch.from_numpy(x)).numpy()[0]
            if zero:
                out_torch = out_torch - model(torch.from_numpy(xt)).numpy()[0]
        x, xt = data.space_to_depth(x, s2d), data.space_to_depth(xt, s2d)
        out_ort = sess.run(None, {"input": x})[0][0]
        if zero:
            out_ort = out_ort - sess.run(None, {"input": xt})[0][0]
        if np.max(np.abs(out_ort - out_torch)) > 1e-5:
            raise SystemExit(f"onnxruntime differs from torch by {np.max(np.abs(out_ort - out_torch))}")
        save_png(ref_dir / f"pair-{j}-target.png", target)
        save_png(ref_dir / f"pair-{j}-current.png", current)
        if j == 0:
            x.astype("<f4").tofile(ref_dir / "pair-0-input.f32")
        pairs.append({"sample": int(i), "q_mm": ds.q_mm[i].tolist(), "target_q_mm": ds.target_q_mm[i].tolist(),
                      "target_png": f"pair-{j}-target.png", "current_png": f"pair-{j}-current.png",
                      "torch": out_torch.tolist(), "onnxruntime": out_ort.tolist()})
    (ref_dir / "reference.json").write_text(json.dumps(
        {"pairs": pairs, "input_f32": "pair-0-input.f32", "input_shape": shape}, indent=2) + "\n")

    card = {
        "onnx": onnx_path.name,
        "reference": f"{ref_dir.name}/reference.json",
        "image_width_px": meta["width_px"],
        "image_height_px": meta["height_px"],
        "downsample": factor,
        "mean": mean,
        "std": std,
        "label_k_per_m": meta["config"]["label_k_per_m"],
        "opset": OPSET,
        "input": "target RGB then current RGB, box-reduced, (v/255 - mean)/std, NCHW [1, 6, h, w], "
                 "then space-to-depth (pixel_unshuffle order) by space_to_depth",
        "output": "tanh(k (q - q*)) per tendon, q in metres",
        "seed": a["seed"],
        "epochs": a["epochs"],
        "train_wall_time_s": metrics["train_wall_time_s"],
        "parameters": metrics["parameters"],
        "zero_at_target": zero,
        "space_to_depth": s2d,
        "heldout": metrics["heldout"],
    }
    if meta.get("camera") is not None:
        # The camera the training images came through: hvs warns when another one loads it.
        card["camera"] = meta["camera"]
    (models / f"{args.name}.json").write_text(json.dumps(card, indent=2) + "\n")

    ho = metrics["heldout"]
    cfg = meta["config"]
    md = [
        f"# Model card: `{args.name}.onnx`",
        "",
        "DLBVS network of hvs: (target image, current image) -> `tanh(k (q - q*))`, k = "
        f"{cfg['label_k_per_m']} per metre (paper eq. (11)).",
        "",
        "## Data",
        f"`hvs dataset` (seed {cfg['seed']}): the paper's spiral (n = {cfg['spiral']['n']}, "
        f"A = {cfg['spiral']['amplitude_mm']} mm, P = {cfg['spiral']['periods']}) towards q* = 0, plus "
        f"{cfg['conditioned']['targets']} random targets (|q*| <= {cfg['conditioned']['target_radius_mm']} mm) "
        f"with {cfg['conditioned']['samples_per_target']} samples each (half within "
        f"{cfg['conditioned']['near_radius_mm']} mm of the target, half anywhere in |q| <= "
        f"{cfg['conditioned']['workspace_radius_mm']} mm); moving light, random black rectangles "
        f"(p = {cfg['augment']['occlusion_probability']}). {meta['width_px']}x{meta['height_px']} RGB. "
        f"Held out: {cfg['heldout_fraction']:.0%} of the spiral samples and of the targets (whole targets).",
        "",
        camera_sentence(meta.get("camera")),
        "",
        "## Training",
        f"{architecture(a, metrics['parameters'])} One network serves every "
        f"target: the fixed-target case of the paper is the same network given the q* = 0 target "
        f"image (figures below). "
        + (f"Estimate = net(target, current) - net(target, target), trained so: zero exactly where the "
           f"current image agrees with the target (the runtime computes net(target, target) once per "
           f"target; card field `zero_at_target`). " if zero else "") + view_pairs(a) + loss_sentence(a) +
        f"Adam, batch {a['batch']}, one-cycle schedule peaking at {a['lr']} (the paper: constant 1e-4 "
        f"when fine-tuning VGG-16), "
        f"{a['epochs']} epochs, seed {a['seed']}, {a['threads']} CPU threads, wall time "
        f"{metrics['train_wall_time_s']:.0f} s.",
        "",
        "## Input",
        f"Target then current image, each reduced by an exact {factor}x{factor} box average to "
        f"{w}x{h}, scaled to [0, 1], normalised (v - {mean}) / {std}; NCHW float32 [1, 6, {h}, {w}]"
        + (f", then space-to-depth by {s2d} (torch's pixel_unshuffle order, done by the "
           f"pre-processing; card field `space_to_depth`): the ONNX input is {shape}" if s2d > 1 else "")
        + ". "
        f"ONNX opset {OPSET} (legacy exporter).",
        "",
        "## Held-out error (label units and tendon mm)",
        *fmt_block("all held-out samples", ho["all"]),
        *fmt_block("fixed target q* = 0 (spiral)", ho["fixed_target"]),
        *fmt_block("held-out random targets", ho["conditioned"]),
        "",
        "## Retrain",
        f"`{args.retrain_command}` (dataset, training, export; CPU). The training step that made "
        f"this model, with every argument it recorded: `{train_command(a)}` (DATA: `hvs dataset "
        f"--config rt-config/dataset.toml`).",
        "",
        *ablation_section(models / f"{args.name}-ablation.json"),
        *notes_section(models / f"{args.name}-notes.md"),
    ]
    (models / f"{args.name}.md").write_text("\n".join(md))
    print(f"wrote {onnx_path}, {models / (args.name + '.json')}, {models / (args.name + '.md')}, {ref_dir}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
