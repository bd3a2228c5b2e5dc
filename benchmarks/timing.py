"""Shared timing helper of the benchmark scripts (imported as a sibling module)."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np


def median_ms(fn: Callable[[], object], reps: int) -> float:
  """Median wall milliseconds of fn() over `reps` calls, after one warm-up call."""
  fn()
  times = []
  for _ in range(reps):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return float(np.median(times) * 1e3)


def interleaved_ms(fns: dict[str, Callable[[], object]], reps: int) -> dict[str, float]:
  """Median wall milliseconds of each fn over `reps` rounds that call every fn once in turn,
  after one warm-up round: a machine whose speed drifts (a shared VM) slows all alike."""
  for fn in fns.values():
    fn()
  times = {name: [] for name in fns}
  for _ in range(reps):
    for name, fn in fns.items():
      start = time.perf_counter()
      fn()
      times[name].append(time.perf_counter() - start)
  return {name: float(np.median(t) * 1e3) for name, t in times.items()}
