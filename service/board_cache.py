"""Rendered leaderboard responses, keyed on the suite's visibility generation in the database.

Two generations decide what an entry is worth:
- the suite's ``generation`` column (crud.set_release, register_bundle), read from the database
  on every serve by every process: an entry rendered under another generation is never served,
  however fresh, so a release or hide by any process (the admin CLI, another API worker) takes
  effect on the next request, even when a background refresh keeps failing;
- this process's score generation (service.scoring): a new score makes entries *stale*, not
  missing. A stale entry is served while one background refresh per key runs, and only once it is
  ``debounce_s`` old, so a burst of scores costs at most one render per key per ``debounce_s``
  instead of one per score (issue 9: scoring cleared the cache on every score).

Past ``ttl_s`` an entry is stale too (scores written by other processes show up within about
``ttl_s``); past ``max_stale_s`` it is dropped, so a refresh that keeps failing cannot keep an
old board alive.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Entry:
    born: float
    score_gen: int
    suite_gen: int | None
    value: object


class BoardCache:
    """Cache of rendered boards; see the module docstring for when an entry is served."""

    def __init__(self, ttl_s: float, max_entries: int = 256, debounce_s: float = 0.25,
                 max_stale_s: float | None = None):
        self.ttl_s, self.max_entries, self.debounce_s = ttl_s, max_entries, debounce_s
        self.max_stale_s = max_stale_s if max_stale_s is not None else max(30.0, 10 * ttl_s)
        self._items: dict = {}
        self._aliases: dict[bytes, object] = {}  # raw query string -> the key its validation gave
        self._locks: dict = {}
        self._refreshing: set = set()
        self._lock = threading.Lock()

    def lookup(self, key, suite_gen: int | None) -> tuple[object | None, bool]:
        """(value or None, whether it needs a refresh) for the suite's current generation."""
        from .scoring import scores_generation

        if self.ttl_s <= 0:
            return None, True
        with self._lock:
            hit: Entry | None = self._items.get(key)
        if hit is None or hit.suite_gen != suite_gen:
            return None, True
        age = time.monotonic() - hit.born
        if age > self.max_stale_s:
            return None, True
        rescored = hit.score_gen != scores_generation() and age >= self.debounce_s
        return hit.value, rescored or age > self.ttl_s

    def get(self, key, suite_gen: int | None):
        """A fresh value or None."""
        value, stale = self.lookup(key, suite_gen)
        return None if stale else value

    def remember_query(self, query_string: bytes, key) -> None:
        """Record that this raw query string validated to ``key`` (a pure function of the string)."""
        if len(self._aliases) >= 4 * self.max_entries:
            self._aliases.clear()
        self._aliases[query_string] = key

    def key_for_query(self, query_string: bytes):
        """The key an earlier request with this exact query string validated to, or None."""
        return self._aliases.get(query_string)

    def lock(self, key) -> threading.Lock:
        """One lock per key: concurrent misses compute once (no thundering herd)."""
        with self._lock:
            return self._locks.setdefault(key, threading.Lock())

    def begin_refresh(self, key) -> bool:
        """True if the caller should refresh ``key`` (no other refresh of it is running)."""
        with self._lock:
            if key in self._refreshing:
                return False
            self._refreshing.add(key)
            return True

    def refreshing(self) -> bool:
        """Whether any background refresh is running."""
        with self._lock:
            return bool(self._refreshing)

    def end_refresh(self, key) -> None:
        """Mark the background refresh of ``key`` as finished."""
        with self._lock:
            self._refreshing.discard(key)

    def put(self, key, score_gen: int, suite_gen: int | None, value) -> None:
        """Store a value rendered after reading both generations (read them *before* the query)."""
        if self.ttl_s <= 0:
            return
        with self._lock:
            if len(self._items) >= self.max_entries:
                self._items.clear()
                self._locks = {k: v for k, v in self._locks.items() if v.locked()}
            self._items[key] = Entry(time.monotonic(), score_gen, suite_gen, value)
