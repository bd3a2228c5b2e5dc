"""Output folders checked before any work: a command that cannot write its results says so
at once, not after the computation, and a refused command leaves nothing behind."""

from __future__ import annotations

import os
import tempfile


def writable_folder(path: str, flag: str = "--out") -> str:
  """`path` if it is, or can be made, a folder this process writes in; else a ValueError naming
  the flag, the path and the reason. Nothing is created: a probe file is written and removed in
  the folder, or in its nearest existing parent when it does not exist yet."""
  if os.path.exists(path) and not os.path.isdir(path):
    raise ValueError(f"{flag} {path}: exists and is not a folder")
  parent = os.path.abspath(path)
  while not os.path.exists(parent):
    parent = os.path.dirname(parent)
  if not os.path.isdir(parent):
    raise ValueError(f"{flag} {path}: cannot write there ({parent} is a file, not a folder)")
  try:
    with tempfile.NamedTemporaryFile(dir=parent, prefix=".write-probe-"):
      pass
  except OSError as e:
    raise ValueError(f"{flag} {path}: cannot write there ({e.strerror or e})") from e
  return path
