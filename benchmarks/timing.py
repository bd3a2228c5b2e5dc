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
