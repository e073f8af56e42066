"""``policy=flow``: a pi0-style policy (the compact VLA's prefix + an action expert that denoises action
chunks by flow matching); ``config.py`` holds its settings, ``model.py`` the network."""
from .. import lazy_model

__getattr__ = lazy_model(__name__)
