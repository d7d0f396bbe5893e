"""Training, evaluation and ONNX export of the hvs DLBVS network.

Modules: ``data`` (reads ``hvs dataset`` folders, the pre-processing shared with Rust),
``model`` (the CNN), ``train`` (command line: training), ``evaluate`` (held-out errors in label
units and in mm), ``export`` (ONNX, model card, parity references).
"""
