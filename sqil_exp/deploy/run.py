"""Deploy a finished run: export its policies to ONNX, check the INT8 model against the run's own
fake-quant policy on demo states and in the simulator, and write ``<run_dir>/deploy/check.json``.

    python -m sqil_exp.deploy run_dir=multirun/mujoco/walker_stand/method=sqil,seed=0 [key=value ...]

The exporter is picked by the policy's ``export_kind`` (:func:`sqil_exp.deploy.common.exporter_for`):
an MLP / CNN policy's is ``onnx_int8`` (:mod:`sqil_exp.deploy.onnx_int8`, whose docstring lists the
files it writes). A ``CompactVLA`` (an awq / quarot run) is ``vla_ort`` (:mod:`sqil_exp.deploy.vla_ort`): INT4 / INT8 weight-only
``MatMulNBits`` graphs (vision, prefill, decode) built from the run's own codes, checked token by
token against its torch policy on demo states and in paired LIBERO episodes;
``accuracy_level``, ``lora``, ``prefill`` and ``vla_batch`` are its keys, ``bits`` does not apply (the codes'
width is the run's).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict

from . import flow_ort, onnx_int8, vla_ort  # noqa: F401 - registers the exporters
from .common import (MODES, DeployConfig, Exporter, Job, RunFolder, exporter_for, load_policies, open_run,
                     rollout_jobs)
from .onnx_export import DeployError
from .onnx_int8 import OrtPolicy, batch_size_for

__all__ = ["MODES", "DeployConfig", "DeployError", "OrtPolicy", "RunFolder", "batch_size_for", "deploy", "main",
           "open_run", "parse", "rollout_jobs"]


def _deploy(cfg: DeployConfig) -> tuple[Exporter, dict]:
    cfg.check()
    run = open_run(cfg.run_dir, cfg.policy)
    t_start = time.time()
    fp, q = load_policies(run)
    exporter = exporter_for(fp)
    return exporter, exporter.export(Job(cfg, run, fp, q, t_start))


def deploy(cfg: DeployConfig) -> dict:
    """Export the run ``cfg.run_dir`` with its policy's exporter, check it, write ``check.json``; the entry."""
    return _deploy(cfg)[1]


def parse(argv: list[str]) -> DeployConfig:
    from omegaconf import OmegaConf

    bad = [a for a in argv if "=" not in a]
    if bad:
        raise DeployError(f"arguments are key=value (e.g. run_dir=...), got {bad}")
    base = OmegaConf.structured(DeployConfig)
    try:
        merged = OmegaConf.merge(base, OmegaConf.from_dotlist(argv))
    except Exception as e:   # unknown key or wrong type: OmegaConf's message names it
        raise DeployError(str(e).splitlines()[0]) from e
    return DeployConfig(**OmegaConf.to_container(merged))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
        print("keys (defaults):")
        for k, v in asdict(DeployConfig()).items():
            print(f"  {k}={v}")
        return 0
    try:
        cfg = parse(argv)
        exporter, entry = _deploy(cfg)
    except DeployError as e:
        print(f"sqil_exp.deploy: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(exporter.printable(entry), indent=2))
    return 0
