"""Run a compilation in a child process that may die, and read what XLA wrote before it did.

Compiling the `full` train step for a TPU needs more host memory than a small machine has (24 GiB
were not enough for v5e's code generation), and the kernel's OOM killer ends the process without
a Python exception. `run_isolated` runs `fn(report, *args)` in a spawned child with XLA dumping
into `dump_dir`; `report(dict)` sends partial results as they come (after lowering, after
compiling), and the child is stopped before the machine runs out of memory or time.
`buffer_assignment(dump_dir, module)` reads XLA's memory-usage report: the HBM the program is
assigned, which XLA writes (and checks against the chip) before code generation.
"""

from __future__ import annotations

import glob
import json
import multiprocessing as mp
import os
import re
import time
from typing import Any, Callable

GIB = 2**30


def _available_gib() -> float:
  with open("/proc/meminfo") as f:
    fields = dict(line.split(":", 1) for line in f)
  return int(fields["MemAvailable"].split()[0]) * 1024 / GIB


def _child(path: str, dump_dir: str, fn: Callable, args: tuple) -> None:
  flags = os.environ.get("XLA_FLAGS", "")
  os.environ["XLA_FLAGS"] = f"{flags} --xla_dump_to={dump_dir} --xla_dump_hlo_pass_re=NONE"

  def report(values: dict) -> None:  # one JSON line, on disk before the next step starts
    with open(path, "a") as f:
      f.write(json.dumps(values) + "\n")
      f.flush()
      os.fsync(f.fileno())

  try:
    fn(report, *args)
  except Exception as e:  # noqa: BLE001 (sent to the parent, which decides)
    report({"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"})


def run_isolated(fn: Callable, args: tuple, dump_dir: str, timeout_s: float,
                 min_available_gib: float = 1.5, stop_when: Callable[[], bool] | None = None
                 ) -> tuple[dict, str | None]:
  """(merged reports, why the child was stopped or died; None if it finished). stop_when():
  stop the child early once it returns True (e.g. the buffer assignment was written)."""
  path = os.path.join(dump_dir, "reports.jsonl")
  child = mp.get_context("spawn").Process(target=_child, args=(path, dump_dir, fn, args),
                                          daemon=True)
  child.start()
  stopped, start = None, time.monotonic()
  while child.is_alive():
    if _available_gib() < min_available_gib:
      stopped = f"stopped: the host had under {min_available_gib} GiB of memory left"
    elif time.monotonic() - start > timeout_s:
      stopped = f"stopped after {timeout_s:.0f} s"
    elif stop_when is not None and stop_when():
      stopped = "stopped once the buffer assignment was written"
    if stopped:
      child.kill()
      break
    child.join(1.0)
  child.join()
  if stopped is None and child.exitcode:
    stopped = f"died with exit code {child.exitcode}"
  merged: dict[str, Any] = {}
  if os.path.isfile(path):
    for line in open(path):
      merged |= json.loads(line)
  return merged, stopped


def _reports(dump_dir: str, module: str) -> list[str]:
  return sorted(glob.glob(os.path.join(dump_dir, f"*{module}*memory-usage-report.txt")))


def assignment_written(dump_dir: str, module: str) -> bool:
  """Whether XLA has written (and finished writing) the module's memory-usage report."""
  reports = _reports(dump_dir, module)
  if not reports:
    return False
  size = os.path.getsize(reports[-1])
  time.sleep(2.0)
  return size > 0 and os.path.getsize(reports[-1]) == size


def buffer_assignment(dump_dir: str, module: str) -> dict | None:
  """XLA's assigned HBM for the dumped module whose name contains `module` (GiB), with the
  largest buffers; None if XLA did not get that far."""
  reports = _reports(dump_dir, module)
  if not reports:
    return None
  text = open(reports[-1]).read()
  total = re.search(r"Memory Space: default.*?\nTotal bytes: (\d+)", text, re.S)
  rows = re.findall(r"^\s*[\d.]+\w+\(\s*\d+%\);\s*([\d.]+\w+);\s*\d+;\s*\d+;\s*(.+)$", text,
                    re.M)
  return {"assigned_hbm_gib": int(total.group(1)) / GIB if total else None,
          "largest_buffers": [f"{size}: {shapes[:120]}" for size, shapes in rows[:5]]}
