"""A small per-process LRU cache for the expensive objects of the pair datasets (worlds, fragments)."""

from __future__ import annotations

import os
from collections import OrderedDict
from typing import Any, Callable


class ProcessLRU:
    """A small per-process LRU; emptied when the process changes (a forked worker must not reuse the parent's
    Open3D ray-casting scenes) and never pickled (a copy starts empty with the same capacity).

    Args:
        capacity: entries kept (at least 1); the least recently used one is dropped first.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = max(1, int(capacity))
        self._items: OrderedDict[Any, Any] = OrderedDict()
        self._pid = os.getpid()

    def get(self, key: Any, build: Callable[[], Any]) -> Any:
        """The value of ``key``, made by ``build()`` when this process does not hold it."""
        if self._pid != os.getpid():
            self._items.clear()
            self._pid = os.getpid()
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = build()
        self._items[key] = value
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return value

    def __getstate__(self) -> dict[str, Any]:
        return {"capacity": self.capacity}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["capacity"])
