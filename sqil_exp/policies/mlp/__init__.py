"""``policy=mlp``: the physics policy (MLP, Gaussian head); ``config.py`` holds its settings, ``model.py`` the network."""
from .. import lazy_model

__getattr__ = lazy_model(__name__)
