"""Values kept for the life of the process, by a key of everything they are made of.

Jitted programs are traced once per function object: two studies (or two tuners) that build
their own closures trace and lower the same program twice, even when the compiled executable
comes from a cache. A study run again in one process (resumed, from a notebook, the
verification of a resumed tuning run) keeps its programs here instead. The key must name
everything the value depends on; the few most recent values are kept.
"""
from __future__ import annotations

import collections
import threading
from typing import Callable


class ProcessCache:
    """``get(key, make)``: the value kept under ``key``, made by ``make()`` the first time
    (once, even when threads ask at the same time); the ``kept`` most recently used stay."""

    def __init__(self, kept: int = 4):
        self.kept = kept
        self._values: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: str, make: Callable[[], object]):
        with self._lock:
            if key not in self._values:
                self._values[key] = make()
                if len(self._values) > self.kept:
                    self._values.popitem(last=False)
            self._values.move_to_end(key)
            return self._values[key]
