"""Worker processes end with the process that started them.

A pool's workers (evaluation, LIBERO's demo recording) run jobs of minutes. If their parent dies without
closing the pool (``kill -9``, the OOM killer, a ``kill`` of its pid alone), they are re-parented and would
play their job to its end: a core and gigabytes that a restarted run needs, and a recording worker would
record the task the restarted run records too. :func:`exit_with_parent`, a pool's initializer, ends such a
worker within ``poll`` seconds of its parent's death.
"""
from __future__ import annotations

import os
import threading
import time


def exit_with_parent(poll: float = 1.0) -> None:
    """Watch, from a daemon thread, for this process's parent to change (it died: the process was
    re-parented); then end this process at once (its jobs' results have nowhere to go)."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
