"""hvs's lens model against OpenCV, the peer (`src/core/lens.rs` through `hvs camera`).

On a grid of pixels over the whole 2048 x 1536 image of a lens of about 110 degrees across
(fx = 1000.5 px: the edge at tan(55 deg) undistorted), for both distortion models (plumb_bob
with the barrel of such a lens, k1 = -0.3; equidistant): hvs's projection of
the rays equals cv2.projectPoints (fisheye.projectPoints) and its inverse equals
cv2.undistortPointsIter (fisheye.undistortPoints), both to 1e-6 px.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
HVS = Path(os.environ.get("HVS_BIN", REPO / "target" / "debug" / "hvs"))

FX, FY, CX, CY = 1000.5, 1001.0, 1023.25, 767.75
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
LENSES = {
    "plumb_bob": [-0.3, 0.1, 0.001, -0.0005, -0.01],
    "equidistant": [0.02, -0.01, 0.004, -0.001],
}
TOLERANCE_PX = 1e-6


def calibration_file(tmp_path: Path, model: str) -> Path:
    d = LENSES[model]
    path = tmp_path / f"{model}.yaml"
    path.write_text(
        "image_width: 2048\nimage_height: 1536\ncamera_name: peer\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: {K.ravel().tolist()}}}\n"
        f"distortion_model: {model}\n"
        f"distortion_coefficients: {{rows: 1, cols: {len(d)}, data: {d}}}\n"
    )
    return path


def hvs_camera(command: str, calibration: Path, rows: np.ndarray) -> np.ndarray:
    text = "\n".join(" ".join(repr(float(v)) for v in row) for row in rows) + "\n"
    out = subprocess.run(
        [str(HVS), "camera", command, "--calibration", str(calibration)],
        input=text,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split("\n")
    lines = [line for line in out if line]
    assert "none" not in lines, f"hvs camera {command} gave no answer for some points"
    return np.array([[float(v) for v in line.split()] for line in lines])


def pixel_grid() -> np.ndarray:
    """Every 64 px over the whole image, the borders and corners included."""
    us = np.linspace(0.0, 2047.0, 33)
    vs = np.linspace(0.0, 1535.0, 25)
    return np.array([(u, v) for v in vs for u in us])


def opencv_undistort(model: str, pixels: np.ndarray) -> np.ndarray:
    d = np.array(LENSES[model])
    pts = pixels.reshape(-1, 1, 2)
    if model == "plumb_bob":
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
        n = cv2.undistortPointsIter(pts, K, d, None, None, criteria)
    else:
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
        n = cv2.fisheye.undistortPoints(pts, K, d, criteria=criteria)
    return n.reshape(-1, 2)


def opencv_project(model: str, rays: np.ndarray) -> np.ndarray:
    d = np.array(LENSES[model])
    pts = np.column_stack([rays, np.ones(len(rays))]).reshape(-1, 1, 3)
    zero = np.zeros(3)
    if model == "plumb_bob":
        px, _ = cv2.projectPoints(pts, zero, zero, K, d)
    else:
        px, _ = cv2.fisheye.projectPoints(pts, zero, zero, K, d)
    return px.reshape(-1, 2)


@pytest.mark.parametrize("model", sorted(LENSES))
def test_projection_and_its_inverse_equal_opencv(tmp_path: Path, model: str) -> None:
    cal = calibration_file(tmp_path, model)
    pixels = pixel_grid()
    # Unproject: hvs's rays against OpenCV's, compared as pixels (times the focal length).
    ours = hvs_camera("unproject", cal, pixels)
    theirs = opencv_undistort(model, pixels)
    gap_px = np.abs(ours - theirs) * np.array([FX, FY])
    assert gap_px.max() <= TOLERANCE_PX, f"unproject: {gap_px.max():.3g} px apart"
    # Project: the same rays through both models land on the same pixels, and on the grid.
    ours_px = hvs_camera("project", cal, np.column_stack([theirs, np.ones(len(theirs))]))
    theirs_px = opencv_project(model, theirs)
    assert np.abs(ours_px - theirs_px).max() <= TOLERANCE_PX
    assert np.abs(ours_px - pixels).max() <= TOLERANCE_PX


def test_a_barrel_lens_bends_the_corners_by_hundreds_of_pixels(tmp_path: Path) -> None:
    """The control: the grid's corners are far from where an ideal pinhole puts them, so the
    agreement above is the distortion's, not a pinhole's."""
    cal = calibration_file(tmp_path, "plumb_bob")
    corner = np.array([[0.0, 0.0]])
    ray = hvs_camera("unproject", cal, corner)[0]
    pinhole = np.array([(0.0 - CX) / FX, (0.0 - CY) / FY])
    assert np.abs(ray - pinhole).max() * FX > 100.0
