"""The pace of a loop over steps: steps/s since the last report and the time left."""

from __future__ import annotations

import time


def duration(seconds: float) -> str:
  """h:mm:ss."""
  s = int(round(max(seconds, 0.0)))
  return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Progress:
  """Steps done of `total`, counted from `first` (a resumed run starts past 0)."""

  def __init__(self, first: int, total: int):
    self.first, self.total = first, total
    self.restart()

  def restart(self) -> None:
    """Start the clocks now (after compilation: the ETA is the steps', not the compiler's)."""
    self.t_first = self.t_last = time.perf_counter()
    self.done_last = self.first

  def rate(self, done: int) -> float:
    """Steps per second since the last call (or the restart)."""
    now = time.perf_counter()
    rate = (done - self.done_last) / max(now - self.t_last, 1e-9)
    self.t_last, self.done_last = now, done
    return rate

  def eta(self, done: int) -> float:
    """Seconds left at the mean pace since the restart (evaluations and checkpoints count)."""
    spent = time.perf_counter() - self.t_first
    return (self.total - done) * spent / max(done - self.first, 1)

  def line(self, done: int, text: str, rate: float) -> str:
    """`step   25/1500  <text>  2.84 steps/s  ETA 0:08:40`."""
    width = len(str(self.total))
    return (f"step {done:{width}d}/{self.total}  {text}  {rate:.2f} steps/s  "
            f"ETA {duration(self.eta(done))}")
