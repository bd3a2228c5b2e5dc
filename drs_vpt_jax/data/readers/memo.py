"""A per-instance cache for readers, left out of their pickles.

`functools.cache` on a method keys on `self` and keeps every instance (and its arrays, maps and
open handles) alive for the process; a source sent to loader workers would also carry what it
had cached. `Memo.memo(key, make)` keeps `make()`'s value on the instance instead, and
`__getstate__` drops it, so each worker builds what it uses.
"""

from __future__ import annotations

from typing import Any, Callable, Hashable


class Memo:
  """Mixin: `self.memo(key, make)` -> make()'s value, made once per instance."""

  def memo(self, key: Hashable, make: Callable[[], Any]) -> Any:
    cache = self.__dict__.setdefault("_memo", {})
    if key not in cache:
      cache[key] = make()
    return cache[key]

  def __getstate__(self) -> dict:
    state = dict(self.__dict__)
    state.pop("_memo", None)
    return state
