"""``bench_ort --serve``: one timed run per request, a ready line first, a bad request refused."""

from __future__ import annotations

import io
import json

from hvs_tools import bench_ort


class FakeSession:
    def __init__(self) -> None:
        self.runs = 0

    def run(self, _outputs, _feeds) -> None:
        self.runs += 1


def test_serve_answers_each_run_request_with_one_timed_run() -> None:
    sess, out = FakeSession(), io.StringIO()
    rc = bench_ort.serve(sess, "x", None, "9.9", stdin=io.StringIO("run\nrun\nrun\n"), stdout=out)
    lines = out.getvalue().splitlines()
    assert rc == 0 and sess.runs == 3
    assert json.loads(lines[0]) == {"ready": True, "runtime": "onnxruntime 9.9"}
    assert len(lines) == 4 and all(float(v) >= 0.0 for v in lines[1:])


def test_serve_refuses_an_unknown_request() -> None:
    sess = FakeSession()
    rc = bench_ort.serve(sess, "x", None, "9.9", stdin=io.StringIO("run\nfly\nrun\n"), stdout=io.StringIO())
    assert rc == 2 and sess.runs == 1
