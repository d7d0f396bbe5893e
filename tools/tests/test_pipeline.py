"""Smoke test of the whole DLBVS pipeline on a tiny dataset: `hvs dataset` (deterministic and
resumable), reading it in Python, one epoch of training, ONNX export with onnxruntime/torch
parity, and the tract parity check of the exported model (`hvs model-check`)."""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hvs_tools import ablation, data, evaluate, export, train

REPO = Path(__file__).resolve().parents[2]
HVS = Path(os.environ.get("HVS_BIN", REPO / "target" / "debug" / "hvs"))

TINY = """
seed = 3
label_k_per_m = 10.0
heldout_fraction = 0.25
[spiral]
n = 24
amplitude_mm = 10.0
periods = 2.0
[conditioned]
targets = 4
samples_per_target = 6
target_radius_mm = 3.0
workspace_radius_mm = 14.0
near_fraction = 0.5
near_radius_mm = 2.5
[augment]
light_min_mm = [-400.0, -400.0, 50.0]
light_max_mm = [400.0, 400.0, 450.0]
intensity_range = [0.3, 1.2]
ambient_range = [0.2, 0.5]
occlusion_probability = 0.5
occluder_size_px = [15, 70]
"""


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def hvs(*args: str) -> str:
    if not HVS.exists():
        pytest.fail(f"{HVS} not built: run `cargo build` first (tools/test-all.sh does)")
    res = subprocess.run([str(HVS), *args], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr
    return res.stdout


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny")
    (root / "tiny.toml").write_text(TINY)
    hvs("dataset", "--config", str(root / "tiny.toml"), "--config-dir", str(REPO / "rt-config"),
        "--out", str(root / "data"))
    return root


def test_dataset_is_deterministic_and_resumable(tiny: Path) -> None:
    d = tiny / "data"
    before = {f: sha(d / f) for f in ("images.u8", "samples.csv", "targets.u8", "meta.json")}
    # Interrupt: keep 10 samples, then resume.
    frame = 224 * 224 * 3
    with open(d / "images.u8", "r+b") as f:
        f.truncate(10 * frame + 1234)  # a partly written frame too
    lines = (d / "samples.csv").read_text().splitlines(keepends=True)
    (d / "samples.csv").write_text("".join(lines[:12]))
    out = hvs("dataset", "--config", str(tiny / "tiny.toml"), "--config-dir", str(REPO / "rt-config"),
              "--out", str(d))
    assert "38 rendered now" in out, out
    assert {f: sha(d / f) for f in before} == before
    # A fresh folder with the same seed gives the same bytes.
    hvs("dataset", "--config", str(tiny / "tiny.toml"), "--config-dir", str(REPO / "rt-config"),
        "--out", str(tiny / "again"))
    assert sha(tiny / "again" / "images.u8") == before["images.u8"]


def test_dataset_reads_in_python_with_paper_labels(tiny: Path) -> None:
    ds = data.load(tiny / "data", 2)
    assert ds.images.shape == (48, 3, 112, 112)
    assert ds.targets.shape == (5, 3, 112, 112)
    expected = np.tanh(10.0 * (ds.q_mm - ds.target_q_mm) * 1e-3)
    assert np.allclose(ds.labels, expected, atol=1e-7)
    # The spiral, eq. (9), x = 1..n, towards target 0 = (0, 0).
    x = np.arange(1, 25)
    spiral = np.stack([10 / 24 * x * np.cos(2 * np.pi * 2 * x / 24), 10 / 24 * x * np.sin(2 * np.pi * 2 * x / 24)], 1)
    assert np.allclose(ds.q_mm[:24], spiral, atol=1e-12)
    assert (ds.target_id[:24] == 0).all() and np.allclose(ds.target_q_mm[:24], 0)
    # Held-out conditioned samples come in whole targets.
    for t in np.unique(ds.target_id[24:]):
        assert len(set(ds.heldout[24:][ds.target_id[24:] == t])) == 1


def test_an_unreadable_dataset_is_refused_naming_the_file(tiny: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny / "data", bad)
    with open(bad / "images.u8", "r+b") as f:
        f.truncate(1000)
    with pytest.raises(ValueError, match=r"images\.u8: size = 1000 bytes"):
        data.load(bad, 2)
    (bad / "meta.json").write_text("{ not json")
    with pytest.raises(ValueError, match=r"meta\.json: not JSON"):
        data.load(bad, 2)
    (bad / "meta.json").unlink()
    with pytest.raises(ValueError, match=r"meta\.json: missing"):
        data.load(bad, 2)


def test_preprocessing_matches_a_direct_computation(tiny: Path) -> None:
    ds = data.load(tiny / "data", 2)
    target, current = data.raw_pair(ds, 30)
    x = data.preprocess_pair(target, current, 2, 0.5, 0.25)
    direct = current.astype(np.float64).reshape(112, 2, 112, 2, 3).mean(axis=(1, 3)) / 255.0
    assert np.allclose(x[0, 3:], ((direct - 0.5) / 0.25).transpose(2, 0, 1), atol=1e-5)


def test_mm_metrics() -> None:
    labels = np.tanh(10.0 * np.array([[1e-3, -2e-3], [5e-3, 0.0]])).astype(np.float32)
    pred = np.tanh(10.0 * np.array([[1.1e-3, -2e-3], [5e-3, 0.1e-3]])).astype(np.float32)
    s = evaluate.summary(pred, labels, np.array([[1.0, -2.0], [5.0, 0.0]]), 10.0)
    assert abs(s["rms_mm"] - 0.1 / np.sqrt(2)) < 1e-4
    assert s["bands"]["2-5 mm"]["count"] == 1 and s["bands"]["5-10 mm"]["count"] == 1
    assert "0-2 mm" not in s["bands"]
    assert abs(s["bands"]["2-5 mm"]["rms_mm"] - 0.1 / np.sqrt(2)) < 1e-4
    near = evaluate.summary(pred, labels, np.array([[0.3, 0.2], [1.5, 0.0]]), 10.0)["bands"]
    assert near["0-0.5 mm"]["count"] == 1 and near["0-2 mm"]["count"] == 2
    assert "occluded" not in near["0-2 mm"]
    split = evaluate.summary(pred, labels, np.array([[0.3, 0.2], [1.5, 0.0]]), 10.0,
                             np.array([False, True]))["bands"]
    assert "occluded" not in split["0-0.5 mm"], "no occluded sample in that band"
    assert split["0-0.5 mm"]["clear"]["count"] == 1
    assert split["0-2 mm"]["occluded"]["count"] == 1 and split["0-2 mm"]["clear"]["count"] == 1
    assert abs(split["0-2 mm"]["occluded"]["rms_mm"] - 0.1 / np.sqrt(2)) < 1e-4


def test_bias_at_the_target_is_the_mean_and_max_of_the_mm_answer() -> None:
    at_target = np.tanh(10.0 * np.array([[0.01e-3, -0.03e-3], [0.0, 0.02e-3]])).astype(np.float32)
    b = evaluate.target_bias(at_target, 10.0)
    assert b["targets"] == 2
    assert abs(b["mean_abs_mm"] - 0.015) < 1e-6 and abs(b["max_abs_mm"] - 0.03) < 1e-6
    assert evaluate.target_bias(np.zeros((0, 2), np.float32), 10.0) == {"targets": 0}


def test_smoke_training_export_and_tract_parity(tiny: Path) -> None:
    import json

    out = tiny / "train"
    assert train.main(["--data", str(tiny / "data"), "--out", str(out), "--epochs", "1",
                       "--threads", "1"]) == 0
    for f in ("model.pt", "metrics.json", "curves.png"):
        assert (out / f).exists()
    models = tiny / "models"
    assert export.main(["--train", str(out), "--data", str(tiny / "data"), "--models", str(models),
                        "--name", "smoke"]) == 0
    for f in ("smoke.onnx", "smoke.json", "smoke.md", "smoke-reference/reference.json"):
        assert (models / f).exists()
    assert "## Notes" not in (models / "smoke.md").read_text()
    # Hand-written notes beside the card survive a re-export.
    (models / "smoke-notes.md").write_text("Reproduced by hand on a lab PC.\n")
    assert export.main(["--train", str(out), "--data", str(tiny / "data"), "--models", str(models),
                        "--name", "smoke"]) == 0
    card = (models / "smoke.md").read_text()
    assert "## Notes\n\nReproduced by hand on a lab PC." in card
    # The exact command that made the model, and the near-target figures.
    assert "python3 -m hvs_tools.train --data DATA --out OUT --epochs 1 --batch 32" in card, card
    assert "--threads 1" in card and "bias at q = q*" in card
    # The default recipe: zero where the images agree, computed by the runtime once per target
    # (model-check below compares tract's relative outputs with the exporter's).
    assert "--zero-at-target" in card
    # ... and the default loss and occluders (train.weighted_mse, augment.Occluders), named.
    assert "--near-weight-mm 1.0" in card and "--occlude 0.9" in card
    assert "weighted by 1 / (1 + abs(dq)inf / 1.0 mm)" in card and "occluder on 90%" in card
    assert json.loads((models / "smoke.json").read_text())["zero_at_target"] is True
    # The card records the camera the dataset was rendered through (hvs warns on another).
    smoke = json.loads((models / "smoke.json").read_text())
    assert smoke["camera"] == json.loads((tiny / "data" / "meta.json").read_text())["camera"]
    assert smoke["camera"]["distortion"] == "none" and smoke["camera"]["width_px"] == 224
    assert "Camera (card field `camera`" in card
    report = hvs("model-check", "--card", str(models / "smoke.json"))
    assert "reference pairs" in report


def test_an_exported_model_evaluates_through_onnxruntime_as_in_training(tiny: Path) -> None:
    import json

    models = tiny / "models"
    if not (models / "smoke.json").exists():
        pytest.skip("needs the smoke export")
    out = tiny / "evaluate.json"
    assert evaluate.main(["--card", str(models / "smoke.json"), "--data", str(tiny / "data"),
                          "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    want = json.loads((tiny / "train" / "metrics.json").read_text())["heldout"]
    for name in ("all", "fixed_target", "conditioned"):
        assert got[name]["count"] == want[name]["count"]
        if want[name]["count"]:
            assert abs(got[name]["rms_mm"] - want[name]["rms_mm"]) < 1e-3 * want[name]["rms_mm"]
            gb, wb = got[name]["bias_at_target"], want[name]["bias_at_target"]
            assert gb["targets"] == wb["targets"] > 0
            assert abs(gb["mean_abs_mm"] - wb["mean_abs_mm"]) < 1e-3 * max(wb["mean_abs_mm"], 1e-3)


def test_wrong_output_shape_is_refused_at_start_up(tiny: Path) -> None:
    import json

    import torch

    models = tiny / "models"
    if not (models / "smoke.json").exists():
        pytest.skip("needs the smoke export")

    class ThreeOutputs(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x.mean(dim=(2, 3))[:, :3]

    torch.onnx.export(ThreeOutputs(), torch.zeros(1, 6, 112, 112), str(models / "bad.onnx"),
                      opset_version=17, input_names=["input"], output_names=["label"], dynamo=False)
    card = json.loads((models / "smoke.json").read_text())
    card["onnx"] = "bad.onnx"
    (models / "bad.json").write_text(json.dumps(card))
    res = subprocess.run([str(HVS), "model-check", "--card", str(models / "bad.json")],
                         capture_output=True, text=True, cwd=REPO)
    assert res.returncode != 0
    assert "expected [1, 2]" in res.stderr and "bad.onnx" in res.stderr, res.stderr


def test_the_ablation_table_copies_each_report_s_figures(tmp_path: Path) -> None:
    import json

    report = {"all": {"rms_mm": 0.1},
              "fixed_target": {"bands": {"0-2 mm": {"rms_mm": 0.02}}},
              "conditioned": {"bands": {"0-2 mm": {"rms_mm": 0.03}, "0-0.5 mm": {"rms_mm": 0.04}},
                              "bias_at_target": {"mean_abs_mm": 0.0}}}
    (tmp_path / "metrics.json").write_text(json.dumps({"heldout": report}))
    out = tmp_path / "ablation.json"
    assert ablation.main(["--out", str(out), "--row", f"a|b|c|{tmp_path / 'metrics.json'}"]) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert row["figures_mm"] == [0.1, 0.02, 0.03, 0.04, 0.0]
    lines = ablation.render([row])
    assert lines[-1].startswith("| **a**: b | 0.100 | 0.020 | 0.030 | 0.040 | 0.000 | `c` |"), lines
    with pytest.raises(SystemExit):
        ablation.main(["--out", str(out), "--row", "missing fields"])
    # --append keeps the rows (the one of the same name replaced); --card rewrites the section.
    card = tmp_path / "card.md"
    card.write_text("# Card\n\n" + "\n".join(ablation.section([row])) + "\n## Notes\nkept\n")
    report["all"]["rms_mm"] = 0.2
    (tmp_path / "metrics.json").write_text(json.dumps({"heldout": report}))
    rows = [f"a|b2|c|{tmp_path / 'metrics.json'}", f"d|e|f|{tmp_path / 'metrics.json'}"]
    argv = ["--out", str(out), "--append", "--card", str(card)]
    assert ablation.main(argv + [a for r in rows for a in ("--row", r)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["name"], r["change"], r["figures_mm"][0]) for r in rows] == [("a", "b2", 0.2), ("d", "e", 0.2)]
    text = card.read_text()
    assert "| **a**: b2 | 0.200" in text and "| **d**: e | 0.200" in text and "| **a**: b |" not in text
    assert text.startswith("# Card\n") and text.endswith("## Notes\nkept\n"), text
    # A card without the section is refused before anything is written.
    card.write_text("# Card\n")
    before = out.read_text()
    with pytest.raises(SystemExit, match="card.md"):
        ablation.main(argv + ["--row", rows[0]["name"] + f"|x|y|{tmp_path / 'metrics.json'}"])
    assert out.read_text() == before


def test_view_pairs_take_an_unoccluded_training_view_as_the_target(tiny: Path) -> None:
    ds = data.load(tiny / "data", 2)
    train_idx = np.where(~ds.heldout)[0]
    pairs = train.ViewPairs(ds, train_idx, 2.5, seed=0)
    t, c, y = pairs.draw(200)
    assert set(t) <= set(train_idx) and set(c) <= set(train_idx)
    assert not ds.occluded[t].any() and ds.occluded.any()
    assert (np.abs(ds.q_mm[c] - ds.q_mm[t]) <= 2.5).all()
    want = np.tanh(ds.label_k_per_m * (ds.q_mm[c] - ds.q_mm[t]) * 1e-3)
    np.testing.assert_allclose(y, want, rtol=1e-6)
    # Seeded: the same draws again.
    t2, c2, _ = train.ViewPairs(ds, train_idx, 2.5, seed=0).draw(200)
    assert (t2 == t).all() and (c2 == c).all()


def test_training_with_view_pairs_runs_and_records_them(tiny: Path) -> None:
    import json

    out = tiny / "train-pairs"
    assert train.main(["--data", str(tiny / "data"), "--out", str(out), "--epochs", "1",
                       "--threads", "1", "--view-pairs", "4", "--stem-kernel", "1"]) == 0
    args = json.loads((out / "metrics.json").read_text())["args"]
    assert args["view_pairs"] == 4 and args["stem_kernel"] == 1


def test_training_occluders_black_out_one_rectangle_of_the_dataset_s_sizes() -> None:
    from hvs_tools import augment

    meta = {"config": {"augment": {"occluder_size_px": [16, 40]}}}
    sums = np.full((50, 3, 56, 56), 7, dtype=np.uint16)
    occluded = np.arange(50) % 5 == 0
    occ = augment.Occluders(meta, 2, 1.0, seed=3)
    out = occ.apply(sums, occluded)
    assert (sums == 7).all(), "the input is left as it was"
    for i in range(50):
        dark = out[i, 0] == 0
        assert (out[i, 1:] == 0).sum() == 2 * dark.sum() and (out[i][:, ~dark] == 7).all()
        if occluded[i]:
            assert not dark.any()
            continue
        rows, cols = np.flatnonzero(dark.any(1)), np.flatnonzero(dark.any(0))
        assert dark.sum() == len(rows) * len(cols), "one rectangle"
        assert 8 <= len(rows) <= 20 and 8 <= len(cols) <= 20
    again = augment.Occluders(meta, 2, 1.0, seed=3).apply(sums, occluded)
    assert (again == out).all()
    assert augment.Occluders(meta, 2, 0.0, seed=3).apply(sums, occluded) is sums
    with pytest.raises(ValueError, match="1.5"):
        augment.Occluders(meta, 2, 1.5, seed=3)


def test_the_near_weighted_loss_leans_towards_small_displacements() -> None:
    import torch

    k = 10.0
    y = torch.tanh(torch.tensor([[0.0, 0.0], [2e-3, -1e-3]]) * k)  # |dq|inf 0 and 2 mm
    pred = y + torch.tensor([[1e-3, 0.0], [0.0, 3e-3]])
    plain = train.weighted_mse(pred, y, k, 0.0)
    assert torch.isclose(plain, torch.nn.functional.mse_loss(pred, y))
    # Weights 1 and 1 / (1 + 2 / 2) = 0.5: (1 * 0.5e-6 + 0.5 * 4.5e-6) / 1.5.
    want = (0.5e-6 + 0.5 * 4.5e-6) / 1.5
    assert abs(float(train.weighted_mse(pred, y, k, 2.0)) - want) < 1e-9


def test_the_weight_average_follows_each_step_by_its_decay() -> None:
    import torch

    net = torch.nn.Sequential(torch.nn.Linear(2, 1), torch.nn.BatchNorm1d(1))
    avg = train.WeightAverage(net, 0.9)
    w0 = net[0].weight.detach().clone()
    with torch.no_grad():
        net[0].weight.add_(1.0)
        net[1].num_batches_tracked.fill_(5)
    avg.update(net)  # first step: decay min(0.9, 2 / 11)
    d = 2 / 11
    assert torch.allclose(avg.model[0].weight, d * w0 + (1 - d) * (w0 + 1.0))
    assert int(avg.model[1].num_batches_tracked) == 5, "counters are copied, not averaged"
    for _ in range(200):
        avg.update(net)
    assert torch.allclose(avg.model[0].weight, net[0].weight, atol=1e-6)
    assert not any(p.requires_grad for p in avg.model.parameters())


def test_training_with_a_weight_average_saves_the_averaged_weights(tiny: Path) -> None:
    import json

    import torch

    out = tiny / "train-average"
    assert train.main(["--data", str(tiny / "data"), "--out", str(out), "--epochs", "1",
                       "--threads", "1", "--weight-average", "0.5"]) == 0
    assert json.loads((out / "metrics.json").read_text())["args"]["weight_average"] == 0.5
    plain = tiny / "train-plain"
    assert train.main(["--data", str(tiny / "data"), "--out", str(plain), "--epochs", "1",
                       "--threads", "1"]) == 0
    a = torch.load(out / "model.pt")["state_dict"]
    b = torch.load(plain / "model.pt")["state_dict"]
    assert any(not torch.equal(a[k], b[k]) for k in a), "the average differs from the last weights"


def test_a_patch_embedding_network_trains_exports_and_runs_in_tract(tiny: Path) -> None:
    import json

    import torch

    from hvs_tools import model

    net = model.build("dense", 112, 112, patch=4, stem_channels=96)
    first = net.features[0][0]
    assert first.kernel_size == (4, 4) and first.stride == (4, 4) and first.padding == (0, 0)
    assert net(torch.zeros(2, 6, 112, 112)).shape == (2, 2)
    with pytest.raises(ValueError, match="3x3 patches"):
        model.build("dense", 112, 112, patch=3)
    out = tiny / "train-patch"
    assert train.main(["--data", str(tiny / "data"), "--out", str(out), "--epochs", "1",
                       "--threads", "1", "--patch", "4", "--stem-channels", "96"]) == 0
    assert json.loads((out / "metrics.json").read_text())["args"]["patch"] == 4
    models = tiny / "models-patch"
    assert export.main(["--train", str(out), "--data", str(tiny / "data"), "--models", str(models),
                        "--name", "patch"]) == 0
    card = (models / "patch.md").read_text()
    assert "a 4x4 conv with stride 4 and 96 outputs (a patch embedding" in card
    assert "--patch 4" in card
    assert "reference pairs" in hvs("model-check", "--card", str(models / "patch.json"))
