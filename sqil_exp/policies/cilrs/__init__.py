"""``policy=cilrs``: the driving policy in CILRS's shape; ``config.py`` holds its settings, ``model.py`` the network."""
from .. import lazy_model

__getattr__ = lazy_model(__name__)
