"""A small per-process cache of the heavy, Sun-independent state of frames.

Consecutive datasets that differ only in their illumination (a sun-elevation sweep: frame k
of every point has the same seed, image time, terrain and pose) need the same world,
trajectory, patch schedule, terrain patch, mesh, Mitsuba scene and measurement tables.
:class:`TerrainCache` keeps the last few of each *kind*, keyed by the inputs that determine
them, so the second and later datasets only move the Sun (see
:class:`lunarsim.datasets.sequence.SequenceProducer`).

It only saves time: every cached value is a pure function of its key (the terrain is a
deterministic function of position and the scene is re-lit through opaque drjit variables),
so a frame made with the cache has exactly the bytes of the same frame made without it
(``TerrainCache(maxsize=0)`` never keeps anything; ``tests/datasets`` compares the two).

The cache is an explicit object: the producer owns one (one producer instance per process,
see :func:`lunarsim.datasets.producer.load_producer`) and a caller may hand it another.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

T = TypeVar("T")

#: Entries kept per kind by default: a sweep worker runs the datasets sharing a terrain one
#: after another, so one suffices; two let a neighbouring frame's terrain survive. (One
#: entry of a 1025^2-node patch: ~0.3 GB with its Mitsuba scene.)
DEFAULT_MAXSIZE = 2


def tree_key(tree: Any) -> str:
    """SHA-256 of a JSON-able tree (canonical: sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(tree, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class TerrainCache:
    """Bounded LRU caches, one per kind (``"plan"``, ``"renderer"``, ...).

    Parameters
    ----------
    maxsize : int
        Entries kept per kind (least recently used dropped first); 0 keeps nothing (every
        :meth:`get` builds).

    Attributes
    ----------
    builds, hits : dict str -> int
        Per kind, how many :meth:`get` calls built the value / found it.
    """

    def __init__(self, maxsize: int = DEFAULT_MAXSIZE) -> None:
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 0:
            raise ValueError(f"maxsize = {maxsize!r}: expected an integer >= 0")
        self.maxsize = maxsize
        self._entries: dict[str, OrderedDict[Hashable, Any]] = {}
        self.builds: dict[str, int] = {}
        self.hits: dict[str, int] = {}

    def get(self, kind: str, key: Hashable, build: Callable[[], T]) -> T:
        """The value of ``(kind, key)``, built with ``build()`` when not kept."""
        entries = self._entries.setdefault(kind, OrderedDict())
        if key in entries:
            entries.move_to_end(key)
            self.hits[kind] = self.hits.get(kind, 0) + 1
            return entries[key]
        if self.maxsize and len(entries) >= self.maxsize:  # free the old value before building
            while len(entries) >= self.maxsize:
                entries.popitem(last=False)
        value = build()
        self.builds[kind] = self.builds.get(kind, 0) + 1
        if self.maxsize:
            entries[key] = value
        return value

    def clear(self) -> None:
        """Drop every entry (the counters stay)."""
        self._entries.clear()

    def __len__(self) -> int:
        return sum(len(e) for e in self._entries.values())

    def __repr__(self) -> str:
        return f"TerrainCache(maxsize={self.maxsize}, builds={self.builds}, hits={self.hits})"
