"""`hvs run --mcap` (15 s of real processes) read back with the official MCAP reader (pip `mcap`)
and the official protobuf runtime: every channel has its schema and its log times increase; the
decision rows equal telemetry.csv row for row, and each decision's latency message carries its
row's stages; the frames are numbered as capture numbered them (a gap only where the file's
end record counts a missed frame), each beside the pose it was taken at, and a frame re-rendered
at that pose by `hvs render` equals the recorded one byte for byte.
"""

from __future__ import annotations

import csv
import json
import os

import pytest
from PIL import Image

from test_mcap import assert_row_equal, hvs, raw_image_class, read

DURATION_S = 15
TOPICS = {
    "/camera/image": ("protobuf", "foxglove.RawImage", "protobuf"),
    "/camera/pose": ("json", "hvs.CameraPose", "jsonschema"),
    "/hvs/decision": ("json", "hvs.Decision", "jsonschema"),
    "/hvs/latency": ("json", "hvs.Latency", "jsonschema"),
    "/hvs/status": ("json", "foxglove.Log", "jsonschema"),
    "/hvs/fault": ("json", "foxglove.Log", "jsonschema"),
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap-run")
    out = tmp / "out"
    instance = f"pytest-mcap-{os.getpid()}"
    args = ("run", "--instance", instance, "--duration-s", str(DURATION_S), "--out", str(out))
    hvs(*args, "--mcap")
    return tmp, out, read(out / "run.mcap")


def test_every_channel_has_its_schema_and_times_increase(run):
    _, out, (channels, messages, metadata) = run
    assert set(channels) == set(TOPICS)
    for topic, (encoding, name, schema_encoding) in TOPICS.items():
        channel, schema = channels[topic]
        assert (channel.message_encoding, schema.name, schema.encoding) == (encoding, name, schema_encoding)
    for topic, msgs in messages.items():
        times = [t for t, _ in msgs]
        assert all(a < b for a, b in zip(times, times[1:])), topic
    # The status line each second (the first is printed one second in).
    assert DURATION_S - 2 <= len(messages["/hvs/status"]) <= DURATION_S + 1
    status = json.loads(messages["/hvs/status"][0][1])
    assert status["level"] == 2 and "method" in status["message"]
    assert metadata["hvs"]["clock"] == "CLOCK_MONOTONIC"
    assert metadata["hvs"]["frames"] == "every"


def test_decision_rows_equal_telemetry_csv_row_for_row(run):
    _, out, (_, messages, metadata) = run
    decisions = [json.loads(data) for _, data in messages["/hvs/decision"]]
    with (out / "telemetry.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(decisions) == len(rows) == int(metadata["hvs-end"]["decisions"]) > 20 * DURATION_S
    first = decisions[0]["t_decision_ns"]
    for k, (d, row) in enumerate(zip(decisions, rows)):
        assert_row_equal(d, row, k)
        # On one clock: t_s counts from the first decision; the frame was taken before.
        assert abs((d["t_decision_ns"] - first) * 1e-9 - float(row["t_s"])) < 1e-6, k
        assert d["t_capture_ns"] <= d["t_decision_ns"], k
    latencies = [json.loads(data) for _, data in messages["/hvs/latency"]]
    assert len(latencies) == len(rows)
    for lat, row in zip(latencies, rows):
        assert lat["seq"] == int(row["seq"])
        for stage in ("capture", "hop", "estimate", "wait", "decide", "capture_to_command", "command_to_actuator"):
            text = row[f"{stage}_us"]
            got = lat[f"{stage}_us"]
            assert (got is None) if text == "NaN" else got == float(text), (row["seq"], stage)


def test_frames_are_numbered_posed_and_equal_the_renderers(run):
    tmp, _, (channels, messages, metadata) = run
    RawImage = raw_image_class(channels["/camera/image"][1])
    frames = [RawImage.FromString(data) for _, data in messages["/camera/image"]]
    poses = [json.loads(data) for _, data in messages["/camera/pose"]]
    assert len(frames) == len(poses) == int(metadata["hvs-end"]["frames_seen"]) > 25 * DURATION_S
    seqs = [p["seq"] for p in poses]
    gaps = sum(b - a - 1 for a, b in zip(seqs, seqs[1:]))
    assert seqs[0] >= 1 and all(a < b for a, b in zip(seqs, seqs[1:]))
    assert gaps == int(metadata["hvs-end"]["frames_missed"])
    for img, pose, (t, _) in zip(frames, poses, messages["/camera/image"]):
        assert (img.width, img.height, img.encoding) == (224, 224, "rgb8")
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == pose["t_capture_ns"] == t
    # The start, the middle and the end of the run, drawn again at the pose each was taken at.
    for k in (0, len(frames) // 2, len(frames) - 1):
        q = f"{poses[k]['q1_mm']!r},{poses[k]['q2_mm']!r}"
        png = tmp / f"frame-{k}.png"
        hvs("render", "--q", q, "--out", str(png))
        assert frames[k].data == Image.open(png).convert("RGB").tobytes(), (k, q)
