"""`hvs sim --mcap` read back with the official MCAP reader (pip `mcap`) and the official protobuf
runtime: every channel has its schema; the camera's frames decode as `foxglove.RawImage` through
the schema the file carries, the first equals `hvs render` of the start pose byte for byte and an
occluded one shows the occluder; the decision rows equal telemetry.csv row for row; log times
increase per channel; `--mcap-frames N` keeps every Nth frame and the file says so.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from PIL import Image

REPO = Path(__file__).resolve().parents[2]
HVS = Path(os.environ.get("HVS_BIN", REPO / "target" / "debug" / "hvs"))

ITERATIONS = 40
START = (-10.0, 9.0)
OCCLUDED = range(20, 26)
RECT = (40, 60, 90, 70)  # x, y, width, height (px), as the paper's simulation's occluder


def hvs(*args: str) -> subprocess.CompletedProcess:
    res = subprocess.run([str(HVS), *args], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert res.returncode == 0, f"hvs {' '.join(args)}:\n{res.stdout}\n{res.stderr}"
    return res


def scenario(tmp: Path) -> Path:
    path = tmp / "mcap.toml"
    path.write_text(
        f"""name = "mcap"
description = "The paper's simulation, shortened: HVS from {START} with one occlusion."
config_dir = "{REPO / 'rt-config'}"
methods = ["hvs"]
iterations = {ITERATIONS}
period_s = 0.0333333333333
seed = 1
target_q_mm = [0.0, 0.0]
start_q_mm = [[{START[0]}, {START[1]}]]

[[occlusions]]
from_iteration = {OCCLUDED.start}
to_iteration = {OCCLUDED.stop - 1}
rect_px = [{", ".join(map(str, RECT))}]
"""
    )
    return path


def read(path: Path):
    """Schemas and channels by topic, messages per topic (log time, channel, data), metadata."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        messages: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            messages.setdefault(channel.topic, []).append((message.log_time, message.data))
    channels = {c.topic: (c, summary.schemas[c.schema_id]) for c in summary.channels.values()}
    return channels, messages, metadata


def raw_image_class(schema):
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in files.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def assert_row_equal(decision: dict, row: dict, k: int) -> None:
    """A decision message carries telemetry.csv's row `k` (NaN as null, numbers exactly)."""
    for name, text in row.items():
        got = decision[name]
        if text == "NaN":
            assert got is None, (k, name)
        elif isinstance(got, str):
            assert got == text, (k, name)
        else:
            assert got == float(text) and not math.isnan(got), (k, name, got, text)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    hvs("sim", "--scenario", str(scenario(tmp)), "--out", str(tmp / "out"), "--mcap")
    return tmp


def test_every_channel_has_its_schema_and_times_increase(run):
    channels, messages, metadata = read(run / "out" / "run.mcap")
    assert set(channels) == {"/camera/image", "/hvs/decision"}
    camera, image_schema = channels["/camera/image"]
    assert (camera.message_encoding, image_schema.name, image_schema.encoding) == (
        "protobuf",
        "foxglove.RawImage",
        "protobuf",
    )
    decision, decision_schema = channels["/hvs/decision"]
    assert (decision.message_encoding, decision_schema.encoding) == ("json", "jsonschema")
    properties = json.loads(decision_schema.data)["properties"]
    header = (run / "out" / "telemetry.csv").read_text().splitlines()[0].split(",")
    stamps = {"t_decision_ns", "t_capture_ns", "q1_target_mm", "q2_target_mm"}
    assert set(header) | stamps == set(properties)
    for topic, msgs in messages.items():
        times = [t for t, _ in msgs]
        assert all(a < b for a, b in zip(times, times[1:])), topic
    assert metadata["hvs"]["frames"] == "every"
    assert metadata["hvs"]["method"] == "hvs"


def test_frames_decode_through_the_files_schema_and_equal_the_renderers(run):
    channels, messages, _ = read(run / "out" / "run.mcap")
    RawImage = raw_image_class(channels["/camera/image"][1])
    frames = [(t, RawImage.FromString(data)) for t, data in messages["/camera/image"]]
    assert len(frames) == ITERATIONS
    for t, img in frames:
        assert (img.width, img.height, img.encoding, img.step) == (224, 224, "rgb8", 224 * 3)
        assert img.frame_id == "camera"
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == t
    # The first frame is the start pose as `hvs render` draws it (no noise in this scenario).
    png = run / "start.png"
    hvs("render", "--q", f"{START[0]},{START[1]}", "--out", str(png))
    assert frames[0][1].data == Image.open(png).convert("RGB").tobytes()
    # The first occluded iteration (1-based, so frame index OCCLUDED.start - 1) shows the
    # occluder: its rectangle is black, and the frame before it was not.
    x, y, w, h = RECT
    k = OCCLUDED.start - 1
    for frame, black in ((frames[k][1], True), (frames[k - 1][1], False)):
        box = Image.frombytes("RGB", (224, 224), frame.data).crop((x, y, x + w, y + h))
        assert (set(box.tobytes()) == {0}) == black, k


def test_decision_rows_equal_telemetry_csv_row_for_row(run):
    _, messages, _ = read(run / "out" / "run.mcap")
    decisions = [json.loads(data) for _, data in messages["/hvs/decision"]]
    with (run / "out" / "telemetry.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(decisions) == len(rows) == ITERATIONS
    for k, (d, row) in enumerate(zip(decisions, rows)):
        assert_row_equal(d, row, k)
        # The stamps: the decided frame's capture time is the row's t_s, decided at or after it.
        assert d["t_capture_ns"] == round(float(row["t_s"]) * 1e9), k
        assert d["t_decision_ns"] >= d["t_capture_ns"], k
        assert (d["q1_target_mm"], d["q2_target_mm"]) == (0.0, 0.0), k


def test_frames_can_be_decimated_and_the_file_says_so(run):
    out = run / "every-7"
    hvs("sim", "--scenario", str(run / "mcap.toml"), "--out", str(out), "--mcap", "--mcap-frames", "7")
    _, all_frames, _ = read(run / "out" / "run.mcap")
    _, kept, metadata = read(out / "run.mcap")
    assert [t for t, _ in kept["/camera/image"]] == [t for t, _ in all_frames["/camera/image"]][::7]
    assert [d for _, d in kept["/camera/image"]] == [d for _, d in all_frames["/camera/image"]][::7]
    assert len(kept["/hvs/decision"]) == ITERATIONS
    assert metadata["hvs"]["frames"] == "every 7th, from the first"


def test_the_foxglove_layout_plots_fields_the_file_has(run):
    """docs/foxglove-layout.json: every panel's topic is a channel of the file and every plotted
    field a property of its schema (the wake-up latency is a column of `hvs run`'s rows only)."""
    channels, _, _ = read(run / "out" / "run.mcap")
    layout = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    properties = json.loads(channels["/hvs/decision"][1].data)["properties"]
    runtime_only = {"wake_latency_us"}
    seen = 0
    for panel, config in layout["configById"].items():
        if "imageMode" in config:
            assert config["imageMode"]["imageTopic"] in channels, panel
        for path in config.get("paths", []):
            topic, field = path["value"].split(".", 1)
            assert topic in channels, (panel, topic)
            assert field in properties or field in runtime_only, (panel, field)
            seen += 1
    assert seen >= 10
