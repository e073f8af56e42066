"""Errors a user can fix: the entry points print their one-line message (the key or file and the fix)
instead of a traceback; ``SQIL_FULL_ERROR=1`` (or Hydra's ``HYDRA_FULL_ERROR=1``) shows the traceback."""
from __future__ import annotations

import os


class UserError(ValueError):
    """Bad input or a broken file; the message names the key or file and how to fix it."""


def full_error() -> bool:
    return any(os.environ.get(k, "") not in ("", "0") for k in ("SQIL_FULL_ERROR", "HYDRA_FULL_ERROR"))


class ConfigError(UserError):
    """A config value that cannot work; the message names the key and how to fix it."""


def require(cond: bool, key: str, msg: str) -> None:
    """A config check: raise :class:`ConfigError` ``"<key>: <msg>"`` unless ``cond``."""
    if not cond:
        raise ConfigError(f"{key}: {msg}")
