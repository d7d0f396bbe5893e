"""The control graphs of hvs_tools.kernel_control take the model's input and give its output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from hvs_tools import kernel_control

CARD = Path(__file__).resolve().parents[2] / "models" / "dlbvs.json"


def test_controls_take_the_cards_input_and_give_two_outputs(tmp_path):
    card = json.loads(CARD.read_text())
    shape = kernel_control.input_shape(card)
    cards = kernel_control.write(CARD, tmp_path)
    assert [p.stem for p in cards] == ["stem", "stem-conv2", "gemm", "strided-net"]
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    for path in cards:
        control = json.loads(path.read_text())
        assert control["image_width_px"] == card["image_width_px"]
        assert control["space_to_depth"] == card.get("space_to_depth", 1)
        assert "reference" not in control and control["zero_at_target"] is False
        sess = ort.InferenceSession(str(tmp_path / control["onnx"]))
        (inp,) = sess.get_inputs()
        assert list(inp.shape) == list(shape)
        (y,) = sess.run(None, {inp.name: x})
        assert y.shape == (1, 2) and np.isfinite(y).all()


def test_gemm_refuses_an_input_it_cannot_reshape():
    try:
        kernel_control.Gemm(1000)
    except ValueError as e:
        assert "1000" in str(e)
    else:
        raise AssertionError("Gemm(1000) accepted an input of 1000 elements")
