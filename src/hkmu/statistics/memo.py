"""The last results of the expensive statistics, by the content of their inputs (:class:`Memo`)."""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np


class Memo:
    """The last results of an expensive statistic, by the content of its inputs.

    A study evaluates the same maps more than once (no compensation is the accuracy study; a
    method's compensated set is often the same in two comparisons), and the statistics are
    pure functions of the maps, the sigmas and the settings: equal inputs give a copy of the
    stored result.
    """

    def __init__(self, size: int = 32):
        self.size = size
        self._results: OrderedDict[bytes, dict] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def key(*arrays, **settings) -> bytes:
        h = hashlib.blake2b(digest_size=20)
        for a in arrays:
            a = np.ascontiguousarray(a, dtype=float)
            h.update(repr(a.shape).encode())
            h.update(a.data)
        h.update(repr(sorted(settings.items())).encode())
        return h.digest()

    def get(self, key: bytes, compute: Callable[[], dict]) -> dict:
        with self._lock:
            hit = self._results.get(key)
            if hit is not None:
                self._results.move_to_end(key)
        if hit is None:
            hit = compute()
            with self._lock:
                self._results[key] = hit
                while len(self._results) > self.size:
                    self._results.popitem(last=False)
        return {name: {k: np.array(v) for k, v in d.items()} for name, d in hit.items()}

    def peek(self, key: bytes) -> dict | None:
        """A copy of the stored result of ``key``, or None (nothing is computed)."""
        with self._lock:
            hit = self._results.get(key)
        return None if hit is None else {name: {k: np.array(v) for k, v in d.items()} for name, d in hit.items()}

    def clear(self) -> None:
        with self._lock:
            self._results.clear()


MEMO = Memo()
"""The statistics' memo: the exact statistics and the Monte Carlo of :mod:`hkmu.statistics.accuracy`."""
