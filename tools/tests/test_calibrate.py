"""`hvs camera calibrate` (OpenCV through tools/hvs_tools/calibrate.py) on calibration views that
`hvs render --chessboard` draws through a known lens, with blur and sensor noise: the calibration
finds the lens (fx, fy within 0.2 %, cx, cy within 1 px, overall RMS at most 0.3 px) for both
distortion models; a folder without a board, too few views or images of different sizes end with
an error and write nothing.

The views are 1024 x 768 (the paper's 2048 x 1536 sensor at half scale, so that the unoptimised
debug build renders them in seconds); the full-size figures are in docs/measurements.md.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
HVS = Path(os.environ.get("HVS_BIN", REPO / "target" / "debug" / "hvs"))

# A wide-angle lens at half the paper's sensor (rt-config/lenses/wide-110-plumb-bob.yaml's
# barrel, k1 = -0.3), and a fisheye; OpenCV's pixel convention, as the files give it.
LENSES = {
    "plumb_bob": ((400.25, 400.5, 511.3, 383.9), [-0.3, 0.08, 0.0005, -0.0003, -0.006]),
    "equidistant": ((330.25, 330.5, 511.3, 383.9), [0.02, -0.01, 0.004, -0.001]),
}
BOARD, SQUARE_MM, VIEWS = "9x6", "25", 12


def hvs(*args: str, ok: bool = True) -> subprocess.CompletedProcess:
    res = subprocess.run([str(HVS), *args], capture_output=True, text=True, timeout=600, cwd=REPO)
    if ok:
        assert res.returncode == 0, f"hvs {' '.join(args)}:\n{res.stdout}\n{res.stderr}"
    return res


def lens_file(tmp: Path, model: str) -> Path:
    (fx, fy, cx, cy), d = LENSES[model]
    path = tmp / f"{model}.yaml"
    path.write_text(
        f"image_width: 1024\nimage_height: 768\ncamera_name: truth\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: [{fx}, 0, {cx}, 0, {fy}, {cy}, 0, 0, 1]}}\n"
        f"distortion_model: {model}\n"
        f"distortion_coefficients: {{rows: 1, cols: {len(d)}, data: {d}}}\n")
    return path


def views(tmp: Path, model: str, seed: int) -> Path:
    out = tmp / f"views-{model}"
    hvs("render", "--chessboard", BOARD, "--square-mm", SQUARE_MM, "--views", str(VIEWS),
        "--seed", str(seed), "--calibration", str(lens_file(tmp, model)), "--blur-px", "0.6",
        "--noise-dn", "2", "--out", str(out))
    return out


@pytest.mark.parametrize("model,seed", [("plumb_bob", 1), ("equidistant", 2)])
def test_calibration_finds_the_lens_the_views_were_rendered_through(tmp_path: Path, model, seed):
    folder = views(tmp_path, model, seed)
    truth = json.loads((folder / "truth.json").read_text())
    assert len(truth["views"]) == VIEWS and truth["camera"]["distortion_model"] == model
    # truth.json stays beside the views: the calibration reads images only.
    out, figures = tmp_path / "cam.yaml", tmp_path / "figures.json"
    res = hvs("camera", "calibrate", "--images", str(folder), "--board", BOARD, "--square-mm",
              SQUARE_MM, "--model", model, "--out", str(out), "--json", str(figures))
    got = json.loads(figures.read_text())
    (fx, fy, cx, cy), _ = LENSES[model]
    print(f"{model}: RMS {got['rms_px']:.4f} px over {got['views']} views; fx {got['fx']:.3f} "
          f"fy {got['fy']:.3f} cx {got['cx']:.3f} cy {got['cy']:.3f}; {got['distortion']}")
    assert got["views"] >= VIEWS - 2, got  # at most two views dropped
    assert abs(got["fx"] / fx - 1) <= 0.002 and abs(got["fy"] / fy - 1) <= 0.002, got
    assert abs(got["cx"] - cx) <= 1.0 and abs(got["cy"] - cy) <= 1.0, got
    assert got["rms_px"] <= 0.3, got
    # The file is ROS camera_info of that model, read back by hvs itself (camera.toml's line).
    text = out.read_text()
    assert f"distortion_model: {model}" in text and "image_width: 1024" in text
    assert "sensor_px = [1024, 768]" in res.stdout
    assert "overall RMS" in res.stdout and "view-00.png: RMS" in res.stdout
    assert (tmp_path / "cam-coverage.png").stat().st_size > 0


def calibrate_fails(folder: Path, out: Path) -> str:
    res = hvs("camera", "calibrate", "--images", str(folder), "--board", BOARD, "--square-mm",
              SQUARE_MM, "--out", str(out), ok=False)
    assert res.returncode != 0, res.stdout
    assert not out.exists() and not out.with_name(f"{out.stem}-coverage.png").exists()
    assert "nothing written" in res.stderr, res.stderr
    return res.stderr


def test_no_board_too_few_views_or_mixed_sizes_end_with_an_error_and_write_nothing(tmp_path: Path):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for k, q in enumerate(["0,0", "1,-1", "-2,2"]):
        hvs("render", "--q", q, "--out", str(scenes / f"scene-{k}.png"))
    err = calibrate_fails(scenes, tmp_path / "a.yaml")
    assert "no 9x6 chessboard" in err and "3 images" in err, err

    few = tmp_path / "few"
    hvs("render", "--chessboard", BOARD, "--square-mm", SQUARE_MM, "--views", "3",
        "--calibration", str(lens_file(tmp_path, "plumb_bob")), "--out", str(few))
    err = calibrate_fails(few, tmp_path / "b.yaml")
    assert "3 of 3 images" in err and "--min-views 6" in err, err

    shutil.copy(scenes / "scene-0.png", few / "view-99.png")
    err = calibrate_fails(few, tmp_path / "c.yaml")
    assert "different sizes" in err and "1024x768" in err and "224x224" in err, err
