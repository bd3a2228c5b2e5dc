"""utils/isolated.py: partial reports from a child that dies, early stop, XLA's memory report."""

import os

from drs_vpt_jax.utils import isolated


def _reports_then_dies(report, code):
  report({"lowered": True})
  os._exit(code)  # as the kernel's OOM killer would end it: no exception, no clean-up


def _reports_then_waits(report, path):
  report({"stage": 1})
  open(path, "w").close()
  import time
  time.sleep(3600)  # longer than the guard below: only the stop can end it in time


def test_partial_reports_survive_a_child_that_dies(tmp_path):
  row, stopped = isolated.run_isolated(_reports_then_dies, (9,), str(tmp_path),
                                       timeout_s=600)  # a hang guard: it dies at once
  assert row == {"lowered": True} and stopped == "died with exit code 9"


def test_child_is_stopped_when_asked(tmp_path):
  flag = tmp_path / "ready"
  row, stopped = isolated.run_isolated(_reports_then_waits, (str(flag),), str(tmp_path),
                                       timeout_s=600, stop_when=flag.exists)
  assert row == {"stage": 1} and stopped.startswith("stopped once")


def test_buffer_assignment_reads_xla_memory_report(tmp_path):
  (tmp_path / "module_0010.jit_step.cl_1.after_optimizations-memory-usage-report.txt").write_text(
      "Memory Space: default (color=0)\nTotal bytes: 11458880000 (10.67GiB)\n"
      "  cumulative_size;       size;       offset; used_by_n_values; shapes_list\n"
      "  ------------------------------------------------------------\n"
      "  398.12MiB(  1%);  398.12MiB;   9456123904;                1; f32[392,32,65,128]\n"
      "Memory Space: vmem (color=1)\nTotal bytes: 117440512 (112.00MiB)\n")
  got = isolated.buffer_assignment(str(tmp_path), "jit_step")
  assert abs(got["assigned_hbm_gib"] - 11458880000 / 2**30) < 1e-9
  assert got["largest_buffers"] == ["398.12MiB: f32[392,32,65,128]"]
  assert isolated.buffer_assignment(str(tmp_path), "jit_other") is None
  assert isolated.assignment_written(str(tmp_path), "jit_step")
