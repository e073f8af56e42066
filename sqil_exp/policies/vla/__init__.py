"""``policy=vla``: the compact VLA in OpenVLA's shape (action tokens). ``config.py`` holds its settings, ``model.py`` the network.

The package resolves the model's names lazily (``from sqil_exp.policies.vla import X``), so the config
schema can import ``config.py`` without torch, and policies pickled when the model was one module load.
"""


def __getattr__(name: str):
    import importlib

    if name.startswith("__"):
        raise AttributeError(name)
    return getattr(importlib.import_module(f"{__name__}.model"), name)
