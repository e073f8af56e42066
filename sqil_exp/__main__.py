"""``python -m sqil_exp [+experiment=...] [overrides]``: one pipeline run (or a -m multirun)."""
from __future__ import annotations

import hydra
from omegaconf import DictConfig

from .config import register

register()


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float | None:
    from .pipeline import run_from_hydra
    return run_from_hydra(cfg)


if __name__ == "__main__":
    main()
