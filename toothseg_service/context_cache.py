"""The partition contexts an API process keeps in memory (an LRU, warm caches, one lock per
context so that the clicks on one mesh are serialised).

A mesh job's worker writes the context to ``<data_dir>/jobs/<id>/partition.npz`` on the shared
storage; whichever API process receives a click loads it from there once and keeps the last
:data:`CONTEXT_CACHE_SIZE`.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fastapi import Request

if TYPE_CHECKING:
    from toothseg.interactive.context import PartitionContext

#: partition contexts kept in memory per API process
CONTEXT_CACHE_SIZE = 8


@dataclass
class CachedContext:
    """A loaded, warmed context and the lock that serialises the clicks on it."""

    ctx: PartitionContext
    lock: threading.Lock


class ContextCache:
    """Per-process LRU of partition contexts, keyed by file path, mtime and size.

    A file that is replaced (new mtime or size) is loaded again; the old entry is dropped.
    Loading one key happens once even when several requests ask for it at the same time.
    """

    def __init__(self, capacity: int = CONTEXT_CACHE_SIZE) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._items: OrderedDict[tuple[str, int, int], CachedContext] = OrderedDict()
        self._loading: dict[tuple[str, int, int], threading.Lock] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def _hit(self, key: tuple[str, int, int]) -> CachedContext | None:
        """The entry of ``key``, made the most recent, or None (call with ``_lock`` held)."""
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            self.hits += 1
        return hit

    def get(self, path: Path) -> tuple[CachedContext, bool]:
        """The context stored at ``path`` and whether it came from memory.

        Raises
        ------
        FileNotFoundError
            No file at ``path``.
        ToothSegError
            The file is not a partition context this version reads.
        """
        st = path.stat()
        key = (str(path), st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._hit(key)
            if hit is not None:
                return hit, True
            loading = self._loading.setdefault(key, threading.Lock())
        with loading:
            with self._lock:
                hit = self._hit(key)
                if hit is not None:
                    return hit, True
            try:
                entry = CachedContext(_load_context(path), threading.Lock())
            finally:
                with self._lock:
                    self._loading.pop(key, None)
            with self._lock:
                for old in [k for k in self._items if k[0] == key[0]]:
                    del self._items[old]
                self._items[key] = entry
                while len(self._items) > self.capacity:
                    self._items.popitem(last=False)
                self.misses += 1
        return entry, False


def _load_context(path: Path) -> PartitionContext:
    from toothseg.interactive.context import PartitionContext
    from toothseg.interactive.partition import PartitionParams

    ctx = PartitionContext.from_bytes(path.read_bytes())
    p = PartitionParams()
    ctx.warm(p.f_s, p.f_l, p.lam)
    return ctx


def context_cache(request: Request) -> ContextCache:
    """The app's context cache (created on first use)."""
    state = request.app.state
    cache = getattr(state, "partition_contexts", None)
    if cache is None:
        cache = state.partition_contexts = ContextCache()
    return cache  # type: ignore[no-any-return]
