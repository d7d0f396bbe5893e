"""Camera calibration from chessboard views for ``hvs camera calibrate`` (OpenCV does the work).

    python -m hvs_tools.calibrate --images DIR --board 9x6 --square-mm 25 \
        [--model plumb_bob|equidistant] --out camera_info.yaml [--coverage coverage.png]

Corners: ``cv2.findChessboardCorners`` refined by ``cv2.cornerSubPix``; calibration:
``cv2.calibrateCameraExtended`` (plumb_bob: k1, k2, p1, p2, k3) or ``cv2.fisheye.calibrate``
(equidistant: k1..k4). Views whose RMS reprojection error exceeds ``--max-view-rms`` are dropped
(named) and the rest calibrated again. Prints the RMS per view and overall and the parameters'
standard deviations (plumb_bob; OpenCV's fisheye module gives none), draws every detected corner
coloured by its error to ``--coverage``, and writes ROS ``camera_info`` YAML. Any failure (no
board, too few views, images of different sizes, an unreadable image) ends with exit status 2 and
a message, and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class CalibrationFailed(Exception):
    """A reason the calibration cannot be made; nothing is written."""


def board_size(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected COLSxROWS inner corners, e.g. 9x6")
    if not (2 <= cols <= 64 and 2 <= rows <= 64):
        raise argparse.ArgumentTypeError(f"{text!r}: corner counts must be in 2..64")
    return cols, rows


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="hvs camera calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("--images", type=Path, required=True, help="folder of chessboard views")
    p.add_argument("--board", type=board_size, required=True, help="inner corners, COLSxROWS")
    p.add_argument("--square-mm", type=float, required=True, help="the board's square (mm)")
    p.add_argument("--model", choices=("plumb_bob", "equidistant"), default="plumb_bob")
    p.add_argument("--out", type=Path, required=True, help="ROS camera_info YAML to write")
    p.add_argument("--coverage", type=Path, help="PNG of every detected corner by its error")
    p.add_argument("--max-view-rms", type=float, default=1.0,
                   help="drop views whose RMS reprojection error is above this (px)")
    p.add_argument("--min-views", type=int, default=6, help="fewest views with a board to calibrate")
    p.add_argument("--camera-name", default="hvs-camera")
    p.add_argument("--json", type=Path, help="also write the figures as JSON (for tests and reports)")
    a = p.parse_args(argv)
    if not a.square_mm > 0:
        p.error(f"--square-mm {a.square_mm} must be positive")
    if a.min_views < 3:
        p.error("--min-views must be at least 3")
    return a


def load_views(folder: Path):
    import cv2

    if not folder.is_dir():
        raise CalibrationFailed(f"{folder}: not a folder")
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationFailed(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    views, size = [], None
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationFailed(f"{f}: not an image OpenCV can read")
        here = (img.shape[1], img.shape[0])
        if size is None:
            size, first = here, f
        elif here != size:
            raise CalibrationFailed(
                f"images of different sizes: {first.name} is {size[0]}x{size[1]}, "
                f"{f.name} is {here[0]}x{here[1]} (one camera, one resolution)")
        views.append((f, img))
    return views, size


def find_corners(views, board):
    """The board's inner corners per view: OpenCV's sector-based detector (its time is bounded:
    the classic one took 200 s on a 2048 x 1536 view it could not find a board in), refined by
    cornerSubPix with a window of most of a square."""
    import cv2

    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    found, missing = [], []
    for f, img in views:
        ok, corners = cv2.findChessboardCornersSB(img, board, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            missing.append(f.name)
            continue
        corners = corners.reshape(-1, 1, 2).astype(np.float32)
        spacing = np.median(np.linalg.norm(np.diff(corners.reshape(-1, 2), axis=0), axis=1))
        half = int(max(3, min(15, spacing * 0.4)))
        corners = cv2.cornerSubPix(img, corners, (half, half), (-1, -1), criteria)
        found.append((f, corners.reshape(-1, 1, 2).astype(np.float32)))
    return found, missing


def object_points(board, square_mm):
    cols, rows = board
    grid = np.zeros((rows * cols, 1, 3), np.float32)
    grid[:, 0, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_mm
    return grid


def calibrate(model, obj, img_pts, size):
    """(rms, K, dist, per-view RMS, per-corner errors, standard deviations or None)."""
    import cv2

    if model == "plumb_bob":
        rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
            obj, img_pts, size, None, None)
        dist = dist.reshape(-1)[:5]
        project = lambda o, r, t: cv2.projectPoints(o, r, t, K, dist)[0]
        std = std_in.reshape(-1)
        names = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
        std = {n: float(s) for n, s in zip(names, std)}
    else:
        # No CALIB_CHECK_COND: it refuses a whole set over one oblique view, which the
        # per-view RMS check below names and drops instead.
        flags = (cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
                 | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS)
        criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        # Started from a pinhole with radial distortion fitted to the same corners: from its
        # default start (a focal length from the image size) the fisheye fit can end far off.
        _, K, _, _, _ = cv2.calibrateCamera(obj, img_pts, size, None, None,
                                            flags=cv2.CALIB_RATIONAL_MODEL)
        dist = np.zeros((4, 1))
        rms, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(
            [o.reshape(1, -1, 3) for o in obj], [p.reshape(1, -1, 2) for p in img_pts], size, K, dist,
            flags=flags, criteria=criteria)
        dist = dist.reshape(-1)[:4]
        project = lambda o, r, t: cv2.fisheye.projectPoints(o.reshape(1, -1, 3), r, t, K, dist)[0]
        std = None
    errors = [np.linalg.norm(project(o, r, t).reshape(-1, 2) - p.reshape(-1, 2), axis=1)
              for o, p, r, t in zip(obj, img_pts, rvecs, tvecs)]
    per_view = [float(np.sqrt(np.mean(e ** 2))) for e in errors]
    rms = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    return rms, K, dist, per_view, errors, std


def ros_yaml(name, size, K, model, dist):
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    fmt = lambda v: ", ".join(repr(float(x)) for x in v)
    return (f"image_width: {size[0]}\nimage_height: {size[1]}\ncamera_name: {name}\n"
            f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{fmt([fx, 0, cx, 0, fy, cy, 0, 0, 1])}]\n"
            f"distortion_model: {model}\n"
            f"distortion_coefficients:\n  rows: 1\n  cols: {len(dist)}\n  data: [{fmt(dist)}]\n"
            f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [{fmt([1, 0, 0, 0, 1, 0, 0, 0, 1])}]\n"
            f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{fmt([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])}]\n")


def coverage_png(size, found, errors, max_error):
    """Every detected corner on a dark image of the camera's size, green (0 px) to red
    (``max_error`` px and more)."""
    import cv2

    img = np.full((size[1], size[0], 3), 32, np.uint8)
    radius = max(2, size[0] // 400)
    for (_, corners), err in zip(found, errors):
        for p, e in zip(corners.reshape(-1, 2), err):
            t = min(1.0, e / max_error)
            colour = (0, int(255 * (1 - t)), int(255 * t))  # BGR
            cv2.circle(img, (int(round(p[0])), int(round(p[1]))), radius, colour, -1)
    return img


def write_atomically(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    tmp.replace(path)


def run(a) -> dict:
    import cv2

    views, size = load_views(a.images)
    found, missing = find_corners(views, a.board)
    cols, rows = a.board
    if not found:
        raise CalibrationFailed(
            f"{a.images}: no {cols}x{rows} chessboard (inner corners) found in any of {len(views)} images")
    if len(found) < a.min_views:
        raise CalibrationFailed(
            f"{a.images}: a {cols}x{rows} board in {len(found)} of {len(views)} images, "
            f"fewer than --min-views {a.min_views}")
    obj = [object_points(a.board, a.square_mm) for _ in found]
    pts = [c for _, c in found]
    rms, K, dist, per_view, errors, std = calibrate(a.model, obj, pts, size)
    dropped = [(f.name, e) for (f, _), e in zip(found, per_view) if e > a.max_view_rms]
    if dropped:
        keep = [i for i, e in enumerate(per_view) if e <= a.max_view_rms]
        if len(keep) < a.min_views:
            raise CalibrationFailed(
                f"only {len(keep)} views within --max-view-rms {a.max_view_rms} px "
                f"(fewer than --min-views {a.min_views}); above it: "
                + ", ".join(f"{n} {e:.3f} px" for n, e in dropped))
        found = [found[i] for i in keep]
        rms, K, dist, per_view, errors, std = calibrate(
            a.model, [obj[i] for i in keep], [pts[i] for i in keep], size)
    if not rms <= a.max_view_rms:
        raise CalibrationFailed(
            f"the fit's overall RMS is {rms:.3f} px, above --max-view-rms {a.max_view_rms} px "
            f"(a lens model that does not fit these views: try the other --model)")
    for f in missing:
        print(f"{f}: no board found", file=sys.stderr)
    for n, e in dropped:
        print(f"{n}: dropped, RMS {e:.3f} px > --max-view-rms {a.max_view_rms}", file=sys.stderr)
    for (f, _), e in zip(found, per_view):
        print(f"{f.name}: RMS {e:.3f} px")
    print(f"overall RMS {rms:.4f} px over {len(found)} views ({a.model}, {size[0]}x{size[1]})")
    print(f"fx {K[0, 0]:.3f} fy {K[1, 1]:.3f} cx {K[0, 2]:.3f} cy {K[1, 2]:.3f} px; "
          f"distortion {', '.join(f'{d:.6f}' for d in dist)}")
    if std is not None:
        print("standard deviations: " + ", ".join(f"{n} {s:.3g}" for n, s in std.items()))
    else:
        print("standard deviations: not given by OpenCV's fisheye calibration")
    yaml = ros_yaml(a.camera_name, size, K, a.model, dist)
    result = {
        "rms_px": rms, "views": len(found), "image_size": list(size), "model": a.model,
        "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
        "distortion": [float(d) for d in dist], "std": std,
        "per_view": {f.name: e for (f, _), e in zip(found, per_view)},
        "no_board": missing, "dropped": [n for n, _ in dropped],
    }
    # Everything is made before anything is written: a failure above leaves no file.
    outputs = [(a.out, yaml.encode())]
    if a.coverage is not None:
        ok, png = cv2.imencode(".png", coverage_png(size, found, errors, max(1.0, a.max_view_rms)))
        if not ok:
            raise CalibrationFailed("cannot encode the coverage PNG")
        outputs.append((a.coverage, png.tobytes()))
    if a.json is not None:
        outputs.append((a.json, (json.dumps(result, indent=2) + "\n").encode()))
    for path, data in outputs:
        write_atomically(path, data)
    print(f"wrote {a.out}" + (f" and {a.coverage}" if a.coverage else ""))
    return result


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    try:
        run(a)
    except CalibrationFailed as e:
        print(f"calibration failed: {e}; nothing written", file=sys.stderr)
        return 2
    except Exception as e:  # an OpenCV error (e.g. a degenerate set of views) is a failure too
        print(f"calibration failed: {type(e).__name__}: {e}; nothing written", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
