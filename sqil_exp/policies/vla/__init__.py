"""``policy=vla``: the compact VLA in OpenVLA's shape (action tokens); ``config.py`` holds its settings, ``model.py`` the network."""
from .. import lazy_model

__getattr__ = lazy_model(__name__)
