"""Ending a worker process whose parent has gone (a crash or a SIGKILL of the server leaves
nobody to shut its process pool down).

Deliberately light (the standard library only): a spawned worker imports this module first,
through its pool initializer, so the watch starts before the worker's heavy imports (numpy,
scipy and the model take seconds on a busy machine) instead of after them.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any

#: How often a worker checks that its parent is still there (seconds).
INTERVAL = 0.25


def watch_parent(parent: int, interval: float = INTERVAL) -> None:
    """End this process (``os._exit``) as soon as ``parent`` is no longer its parent."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def start_learner_worker(parent: int, *init_args: Any) -> None:
    """Pool initializer of the learner's worker: watch ``parent``, then initialise the worker."""
    watch_parent(parent)
    from teach_app.learning.worker import _init_worker

    _init_worker(*init_args)
