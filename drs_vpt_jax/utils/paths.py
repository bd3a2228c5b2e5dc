"""Output folders checked before any work: a command that cannot write its results says so
at once, not after the computation."""

from __future__ import annotations

import os
import tempfile


def writable_folder(path: str, flag: str = "--out") -> str:
  """`path`, created if missing, after a probe file was written and removed there; a
  ValueError naming the flag, the path and the reason otherwise."""
  if os.path.exists(path) and not os.path.isdir(path):
    raise ValueError(f"{flag} {path}: exists and is not a folder")
  try:
    os.makedirs(path, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path, prefix=".write-probe-"):
      pass
  except OSError as e:
    raise ValueError(f"{flag} {path}: cannot write there ({e.strerror or e})") from e
  return path
