"""Deployment export to ONNX Runtime with real integer kernels.

- :mod:`.run`: ``python -m sqil_exp.deploy run_dir=...``: export a finished run with the exporter its
  policy's ``export_kind`` names, check it against the run's own policy on demo states and in the
  simulator, write ``deploy/check.json``;
- :mod:`.common`: what the exporters share (the options, the run folder, state selection, versions,
  the rollout check, ``check.json``) and the exporter registry (``@register_exporter``);
- the exporters: :mod:`.onnx_int8` (MLP / CNN policies with LSQ fake-quant layers: INT8 QDQ /
  integer-op graphs, or ORT's ``quantize_static``), :mod:`.vla_ort` (the token VLA: three ORT graphs
  with MatMulNBits);
- the graph builders they call: :mod:`.onnx_export` (FP32 / fake-quant / learned-integer QDQ export
  of any module whose quantized layers are ``QuantLinear`` / ``QuantConv2d``; ORT's
  ``quantize_static`` as the baseline), :mod:`.vla_export` (the VLA's vision / prefill / decode graphs).
"""
from .common import EXPORTERS, DeployConfig, Exporter, exporter_for, open_run, register_exporter
from .onnx_export import (DeployError, QdqOptions, export_qdq, kernel_report, ort_session, run_batched, static_ptq,
                          torch_to_onnx)
from .onnx_int8 import OrtPolicy
from .run import deploy

__all__ = ["EXPORTERS", "DeployConfig", "DeployError", "Exporter", "OrtPolicy", "QdqOptions", "deploy", "export_qdq",
           "exporter_for", "kernel_report", "open_run", "ort_session", "register_exporter", "run_batched",
           "static_ptq", "torch_to_onnx"]
