"""sqil_exp: saliency-aware quantized imitation learning, as declarative experiments."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")      # headless MuJoCo rendering (dm_control, LIBERO)
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # headless pygame-ce (highway-env; "dummy" draws black)
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
__version__ = "0.1.0"

import logging as _logging

for _name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda"):
    _logging.getLogger(_name).setLevel(_logging.WARNING)
