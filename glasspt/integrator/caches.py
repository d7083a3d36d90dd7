"""Bounded caches for the renderer's jitted functions, compiled executables and device copies.

Their keys name objects (a mesh backend, a pass function) by identity. An ``id()`` alone is no
such name: once its object is freed, Python may give the same id to a new object, which would
then be served the old object's entry. :class:`ByIdentity` therefore holds a reference to its
object, so that while an entry exists its object does too and no other object can have its id;
and every cache is an LRU of a fixed size (:class:`LRUCache`), so a long session that renders
many scenes keeps only the most recently used entries (and lets the objects of the others go).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

__all__ = ["ByIdentity", "LRUCache", "by_identity"]

V = TypeVar("V")


class ByIdentity:
    """A key part equal only to another ``ByIdentity`` of the same object (``is``), hashed by the
    object's id; it keeps the object alive, so the id stays the object's while the key exists."""

    __slots__ = ("obj",)

    def __init__(self, obj: Any) -> None:
        self.obj = obj

    def __hash__(self) -> int:
        return id(self.obj)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ByIdentity) and other.obj is self.obj

    def __repr__(self) -> str:
        return f"ByIdentity({type(self.obj).__name__} at {id(self.obj):#x})"


def by_identity(obj: Any) -> ByIdentity | None:
    """``ByIdentity(obj)``, or None for None (a scene without a mesh has no backend)."""
    return None if obj is None else ByIdentity(obj)


class LRUCache(Generic[V]):
    """At most ``maxsize`` entries; adding one more drops the least recently used (a lookup that
    finds its key counts as a use)."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1 (got {maxsize})")
        self.maxsize = maxsize
        self._entries: OrderedDict[Hashable, V] = OrderedDict()

    def __getitem__(self, key: Hashable) -> V:
        value = self._entries[key]
        self._entries.move_to_end(key)
        return value

    def __setitem__(self, key: Hashable, value: V) -> None:
        self._entries[key] = value
        self._entries.move_to_end(key)
        while len(self._entries) > self.maxsize:
            self._entries.popitem(last=False)

    def get_or_make(self, key: Hashable, make: Callable[[], V]) -> V:
        """The entry for ``key``, made by ``make()`` (and kept) when there is none."""
        if key in self._entries:
            return self[key]
        value = make()
        self[key] = value
        return value

    def __contains__(self, key: Hashable) -> bool:
        return key in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def keys(self) -> list[Hashable]:
        """The keys, least recently used first."""
        return list(self._entries)

    def clear(self) -> None:
        self._entries.clear()
