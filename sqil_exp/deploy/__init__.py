"""Deployment export to ONNX Runtime with real integer kernels.

- :mod:`.onnx_export`: FP32 / fake-quant / learned-integer QDQ export of any module whose
  quantized layers are ``QuantLinear`` / ``QuantConv2d``; ORT's ``quantize_static`` as the baseline;
- :mod:`.run`: ``python -m sqil_exp.deploy run_dir=...``: export a finished run, check its INT8
  actions against the run's fake-quant policy and in the simulator, write ``deploy/check.json``.
"""
from .onnx_export import (DeployError, QdqOptions, export_qdq, kernel_report, ort_session, run_batched, static_ptq,
                          torch_to_onnx)
from .run import DeployConfig, OrtPolicy, deploy, open_run

__all__ = ["DeployConfig", "DeployError", "OrtPolicy", "QdqOptions", "deploy", "export_qdq", "kernel_report",
           "open_run", "ort_session", "run_batched", "static_ptq", "torch_to_onnx"]
