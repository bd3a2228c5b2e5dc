r"""Compile the real programs for a TPU slice on this host, before renting it.

  python -m drs_vpt_jax.aot --config configs/mix.py:full --topology v5e:2x4 [--search]
      [--programs train,registrar] [--batch 1] [--remat dots_no_batch,full] [--json out.json]

With libtpu installed (`pip install -e .[tpu]`), `jax.experimental.topologies` describes a TPU
slice without the hardware, and XLA compiles for it on a CPU host (one process compiles the
whole slice, multi-host slices included). Inputs are abstract (`jax.ShapeDtypeStruct` with
shardings): no array of the model's size is allocated.
  - train: `train.build_training`, the step `train.py` runs (the config's loss, AdamW by
    parameter group, frozen encoder, the FSDP rules, donated state), on the config's mesh
    over the slice, at `--batch` examples per device of the pipeline's shapes
    (`pipeline.blank_batch`: views x image_hw, point_budget raw points, the Sonata caps);
  - registrar: `Registrar`'s inference program (bf16) on one chip, at its point bucket.
Each program compiles in a child process (utils/isolated.py) with XLA dumping its buffer
assignment: the HBM the program is assigned, which XLA checks against the chip before code
generation. Code generation of the `full` train step needs more than the 24 GiB of host memory
of the development VM; the child is then stopped and the row still says whether the program
fits ("assigned"), with "executable: not built". Where the executable is built: per-device
argument / output / temp / code bytes ("peak" = their sum less aliased), XLA's FLOPs (a loop
body counts once: the trunk's scans and the Gauss-Newton iterations are loops), the Pallas
kernels in the HLO, compile time. Always: per-device bytes of params and optimizer state.
`--search` doubles the per-device batch for each remat policy until a program does not fit.
Prints a table and one JSON object; exits 1 if the first train program does not fit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import sys
import tempfile
import time
from typing import Any

os.environ.setdefault("TPU_SKIP_MDS_QUERY", "1")  # no GCE metadata server off a TPU VM
# Compiling needs no chip: several processes may load libtpu at once (no /tmp/libtpu_lockfile).
os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")

from absl import app, flags  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec as P  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from drs_vpt_jax import parallel, train  # noqa: E402
from drs_vpt_jax.data import pipeline  # noqa: E402
from drs_vpt_jax.models import drs_vpt  # noqa: E402
from drs_vpt_jax.models.ptv3_host.prepare import ScanBuilder, worst_case_caps  # noqa: E402
from drs_vpt_jax.registrar import POINT_BUCKETS, forward_fn, scan_shapes  # noqa: E402
from drs_vpt_jax.utils import isolated  # noqa: E402

GIB = 2**30
# HBM per chip (GiB) and TensorCores per chip; a topology device may be one core of a chip.
CHIPS = {"v4": (32, 2), "v5e": (16, 1), "v5p": (95, 2), "v6e": (32, 1)}
COUNTED_TFLOP_PER_EXAMPLE = 30.18  # `full` forward + backward, loop-free count (RESULTS.md)


def topology(name: str) -> tuple[list, float]:
  """(devices, HBM bytes per device) of a named TPU topology, e.g. "v5e:2x4"."""
  from jax.experimental import topologies  # noqa: PLC0415
  chip = name.split(":")[0]
  if chip not in CHIPS:
    raise ValueError(f"topology: unknown chip {chip!r} in {name!r}; expected one of "
                     f"{sorted(CHIPS)}")
  devices = topologies.get_topology_desc(platform="tpu", topology_name=name).devices
  hbm, cores = CHIPS[chip]
  return devices, hbm * GIB * getattr(devices[0], "num_cores", 1) / cores


@contextlib.contextmanager
def uncached():
  """The persistent compile cache off for what compiles inside: a compile-only TPU client
  cannot load an executable, so jax would write each TPU program to the cache and, on every
  later compile, fail to read it back (a warning) and compile it again."""
  enabled = jax.config.jax_enable_compilation_cache
  jax.config.update("jax_enable_compilation_cache", False)
  compilation_cache.reset_cache()  # jax decides once per process whether the cache is used
  try:
    yield
  finally:
    jax.config.update("jax_enable_compilation_cache", enabled)
    compilation_cache.reset_cache()


def _abstract(tree: Any, shardings: Any) -> Any:
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree,
                      shardings)


def _device_bytes(tree: Any) -> int:
  """Bytes one device holds of abstract sharded arrays."""
  return int(sum(math.prod(x.sharding.shard_shape(x.shape)) * x.dtype.itemsize
                 for x in jax.tree.leaves(tree)))


def analyse(compiled, hbm: float, seconds: float) -> dict:
  """Memory (per device), FLOPs and Pallas kernels of a compiled program."""
  mem = compiled.memory_analysis()
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, list) else cost
  peak = (mem.argument_size_in_bytes + mem.output_size_in_bytes - mem.alias_size_in_bytes
          + mem.temp_size_in_bytes + mem.generated_code_size_in_bytes)
  hlo = compiled.as_text()
  return {"argument_gib": mem.argument_size_in_bytes / GIB,
          "output_gib": mem.output_size_in_bytes / GIB, "alias_gib": mem.alias_size_in_bytes / GIB,
          "temp_gib": mem.temp_size_in_bytes / GIB,
          "code_gib": mem.generated_code_size_in_bytes / GIB, "peak_gib": peak / GIB,
          "hbm_gib": hbm / GIB, "fits": bool(peak <= hbm),
          "xla_tflop_per_device": float(cost.get("flops", 0.0)) / 1e12,
          "tpu_custom_calls": hlo.count('custom_call_target="tpu_custom_call"'),
          "compile_s": seconds} | kernels_in(hlo)


def kernels_in(hlo: str) -> dict:
  """The Pallas (Mosaic) kernels named in HLO or StableHLO text."""
  return {"pallas_kernels": sorted(set(re.findall(r"splash_mha_\w+|flash_attention\w*", hlo)))}


def model_config_for(cfg, remat: str | None) -> drs_vpt.DRSVPTConfig:
  config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  if remat is not None:
    config = dataclasses.replace(config, trunk=dataclasses.replace(config.trunk, remat=remat))
  return config


def _training(cfg, devices: list, remat: str | None):
  model_config = model_config_for(cfg, remat)
  mesh = parallel.make_mesh(cfg.mesh.data, cfg.mesh.fsdp, devices=devices)
  params = drs_vpt.abstract_params(model_config)
  state, shardings, step = train.build_training(cfg, model_config, mesh, params)
  return model_config, mesh, _abstract(state, shardings), step


def _abstract_batch(cfg, model_config, mesh, per_device_batch: int, views: int) -> dict:
  pipe, builder = train.pipeline_and_builder(cfg, model_config)
  batch = pipeline.blank_batch(dataclasses.replace(pipe, batch_size=1), builder, views)
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(
      (per_device_batch * mesh.size,) + np.shape(x)[1:], np.asarray(x).dtype,
      sharding=parallel.batch_sharding(mesh)), batch)


def compile_train(cfg, devices: list, per_device_batch: int, views: int,
                  remat: str | None = None):
  """(compiled step, abstract sharded state, mesh): train.py's step for `devices`."""
  model_config, mesh, state, step = _training(cfg, devices, remat)
  batch = _abstract_batch(cfg, model_config, mesh, per_device_batch, views)
  with jax.set_mesh(mesh):  # attention's shard_map needs the mesh while tracing
    lowered = step.lower(state, batch)
  with uncached():
    return lowered.compile(), state, mesh


def analyse_or_refusal(compile_fn, hbm: float) -> dict:
  """analyse(compile_fn()), or where XLA refuses the program for the chip's HBM (its own
  check at compile time) what it needs."""
  start = time.perf_counter()
  try:
    with uncached():
      compiled = compile_fn()
  except jax.errors.JaxRuntimeError as e:
    if "RESOURCE_EXHAUSTED" not in str(e):
      raise
    return out_of_memory(e, hbm, time.perf_counter() - start)
  return analyse(compiled, hbm, time.perf_counter() - start) | {"executable": "built"}


def out_of_memory(error: Exception, hbm: float, seconds: float) -> dict:
  """The analysis row of a program XLA refused for the chip's HBM."""
  text = str(error)
  found = re.search(r"HLO temporaries \(([\d.]+)([GM])\) exceeds available HBM \(([\d.]+)([GM])", text)
  gib = lambda v, u: float(v) / (1 if u == "G" else 1024)
  row = {"fits": False, "hbm_gib": hbm / GIB, "compile_s": seconds,
         "executable": "refused: " + text.splitlines()[0][:300]}
  if found:
    row |= {"temp_gib": gib(*found.group(1, 2)), "available_gib": gib(*found.group(3, 4))}
  return row


def _state_sizes(state: dict, mesh) -> dict:
  return {"mesh": dict(mesh.shape), "params_gib_per_device": _device_bytes(state["params"]) / GIB,
          "opt_state_gib_per_device": _device_bytes(state["opt_state"]) / GIB,
          "params_gib_total": sum(x.size * x.dtype.itemsize
                                  for x in jax.tree.leaves(state["params"])) / GIB}


def _train_child(report, cfg, topology_name: str, per_device_batch: int, views: int,
                 remat: str | None) -> None:
  devices, hbm = topology(topology_name)
  model_config, mesh, state, step = _training(cfg, devices, remat)
  report(_state_sizes(state, mesh) | {"hbm_gib": hbm / GIB,
                                      "trunk_remat": model_config.trunk.remat})
  batch = _abstract_batch(cfg, model_config, mesh, per_device_batch, views)

  def compile_fn():
    with jax.set_mesh(mesh):
      lowered = step.lower(state, batch)
    text = lowered.as_text()
    report({"lowered_tpu_custom_calls": text.count("tpu_custom_call")} | kernels_in(text))
    return lowered.compile()

  report(analyse_or_refusal(compile_fn, hbm))


def _registrar_child(report, cfg, topology_name: str, views: int) -> None:
  devices, hbm = topology(topology_name)
  config = model_config_for(cfg, None).with_compute_dtype(jnp.bfloat16)
  points = cfg.data.pipeline.point_budget
  bucket = next((b for b in POINT_BUCKETS if b >= points), POINT_BUCKETS[-1])
  one = NamedSharding(jax.sharding.Mesh(np.array(devices[:1]), ("one",)), P())
  params = drs_vpt.abstract_params(config)
  builder = ScanBuilder(config.num_point_tokens, config.token_order, cfg.data.grid_size,
                        caps=worst_case_caps(bucket))
  image_hw = tuple(cfg.data.pipeline.image_hw)
  args = (params, jax.ShapeDtypeStruct((1, views) + image_hw + (3,), jnp.uint8),
          jax.ShapeDtypeStruct((1, views, 3, 3), jnp.float32),
          jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), scan_shapes(builder)))
  args = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one), args)
  report({"hbm_gib": hbm / GIB, "bucket": bucket, "image_hw": list(image_hw),
          "params_gib_total": _device_bytes(args[0]) / GIB})
  def compile_fn():
    lowered = forward_fn(drs_vpt.DRSVPT(config)).lower(*args)
    text = lowered.as_text()
    report({"lowered_tpu_custom_calls": text.count("tpu_custom_call")} | kernels_in(text))
    return lowered.compile()

  report(analyse_or_refusal(compile_fn, hbm))


def measure(kind: str, cfg, topology_name: str, timeout_s: float, assignment_only: bool = False,
            **spec) -> dict:
  """One program's row, compiled in a child process (utils/isolated.py). If the child is
  stopped (assignment_only: as soon as the buffer assignment is written) or dies before the
  executable exists, XLA's buffer assignment (written before code generation) still says how
  much HBM the program is assigned and whether it fits."""
  child, module = {"train": (_train_child, "jit_step"),
                   "registrar": (_registrar_child, "lambda")}[kind]
  with tempfile.TemporaryDirectory(prefix="drs_vpt_aot_") as dump:
    start = time.perf_counter()
    until = (lambda: isolated.assignment_written(dump, module)) if assignment_only else None
    row, stopped = isolated.run_isolated(child, (cfg, topology_name, *spec.values()), dump,
                                         timeout_s, stop_when=until)
    if "error" in row:
      raise RuntimeError(f"{kind} program on {topology_name}: {row['error']}")
    assigned = isolated.buffer_assignment(dump, module) or {}
    row |= assigned
    if "fits" not in row:
      hbm = assigned.get("assigned_hbm_gib")
      row |= {"fits": None if hbm is None else bool(hbm <= row["hbm_gib"]),
                         "compile_s": time.perf_counter() - start,
                         "executable": f"not built: the compile {stopped}"}
  return row | {"program": kind} | spec


def search(cfg, topology_name: str, views: int, policies: list[str], max_batch: int,
           timeout_s: float, assignment_only: bool) -> list[dict]:
  """For each remat policy: per-device batches 1, 2, 4, ... until one does not fit."""
  rows = []
  for remat in policies:
    b = 1
    while b <= max_batch:
      row = measure("train", cfg, topology_name, timeout_s, assignment_only,
                    per_device_batch=b, views=views, remat=remat)
      rows.append(row)
      print(format_row(row), flush=True)
      if not row["fits"]:
        break
      b *= 2
  return rows


COLUMNS = (("assigned_hbm_gib", "assigned"), ("peak_gib", "peak GiB"), ("temp_gib", "temp GiB"),
           ("argument_gib", "arg GiB"), ("hbm_gib", "HBM GiB"), ("params_gib_per_device", "params"),
           ("opt_state_gib_per_device", "opt"), ("xla_tflop_per_device", "TFLOP/dev"),
           ("tpu_custom_calls", "kernels"), ("compile_s", "compile s"))


def table_header() -> str:
  return f"{'program':36s} {'fits':>5s} " + " ".join(f"{h:>9s}" for _, h in COLUMNS)


def format_row(r: dict) -> str:
  """One table line; a value XLA did not report shows as '-'."""
  what = (f"train b={r['per_device_batch']} remat={r.get('trunk_remat', r['remat'])}"
          if r["program"] == "train" else f"registrar {r['views']} views +{r.get('bucket')} pts")
  cell = lambda v: f"{'-':>9s}" if v is None else (f"{v:9d}" if isinstance(v, int)
                                                   else f"{v:9.2f}")
  fits = {True: "yes", False: "NO", None: "?"}[r["fits"]]
  return (f"{what:36s} {fits:>5s} " + " ".join(cell(r.get(k)) for k, _ in COLUMNS)
          + f"  {r['executable']}")


def main(argv):
  del argv
  f = flags.FLAGS
  cfg = f.config
  devices, hbm = topology(f.topology)
  hosts = len({d.process_index for d in devices})
  result = {"benchmark": "aot", "date": time.strftime("%Y-%m-%d"), "topology": f.topology,
            "device_kind": devices[0].device_kind, "devices": len(devices), "hosts": hosts,
            "config": cfg.variant, "jax": jax.__version__, "libtpu": _libtpu_version(),
            "counted_tflop_per_example": COUNTED_TFLOP_PER_EXAMPLE
            if cfg.model.preset == "full" else None}
  print(f"{f.topology}: {len(devices)} x {devices[0].device_kind} on {hosts} host(s), "
        f"{hbm / GIB:.1f} GiB HBM per device; config {cfg.variant}", flush=True)
  programs, rows = f.programs.split(","), []
  print(table_header(), flush=True)
  if "train" in programs:
    if f.search:
      rows += search(cfg, f.topology, f.views, f.remat.split(","), f.max_batch, f.timeout,
                     f.assignment_only)
    else:
      rows.append(measure("train", cfg, f.topology, f.timeout, f.assignment_only,
                          per_device_batch=f.batch, views=f.views, remat=None))
      print(format_row(rows[-1]), flush=True)
  if "registrar" in programs:
    rows.append(measure("registrar", cfg, f.topology, f.timeout, f.assignment_only,
                        views=f.views))
    print(format_row(rows[-1]), flush=True)
  result["programs"] = rows
  fitting = [r for r in rows if r["program"] == "train" and r["fits"]]
  if fitting:
    best = max(fitting, key=lambda r: r["per_device_batch"])
    result["largest_fitting_train"] = {k: best.get(k) for k in ("per_device_batch",
                                                                 "trunk_remat")}
  text = json.dumps(result, indent=1)
  print(text)
  if f.json:
    with open(f.json, "w") as fh:
      fh.write(text + "\n")
  train_rows = [r for r in rows if r["program"] == "train"]
  if train_rows and train_rows[0]["fits"] is False:
    print(f"the train step does not fit {devices[0].device_kind} at per-device batch "
          f"{train_rows[0]['per_device_batch']}", file=sys.stderr)
    sys.exit(1)


def _libtpu_version() -> str | None:
  from importlib import metadata  # noqa: PLC0415
  try:
    return metadata.version("libtpu")
  except metadata.PackageNotFoundError:
    return None


if __name__ == "__main__":
  config_flags.DEFINE_config_file("config", "configs/mix.py:full", "Training config.")
  flags.DEFINE_string("topology", "v5e:2x4", "TPU topology name, e.g. v5e:2x4, v5p:2x2x1.")
  flags.DEFINE_string("programs", "train,registrar", "Comma-separated: train, registrar.")
  flags.DEFINE_integer("batch", 1, "Per-device batch of the train step (without --search).")
  flags.DEFINE_integer("views", 4, "Views per example.")
  flags.DEFINE_bool("search", False, "Search the largest per-device batch per remat policy.")
  flags.DEFINE_string("remat", "dots_no_batch,full", "Trunk remat policies for --search.")
  flags.DEFINE_integer("max_batch", 16, "Largest per-device batch --search tries.")
  flags.DEFINE_string("json", None, "Also write the JSON here.")
  flags.DEFINE_float("timeout", 3600, "Seconds one program's compile may take.")
  flags.DEFINE_bool("assignment_only", False, "Stop each compile once XLA has assigned HBM "
                    "(fits or not, in minutes; no executable, FLOPs or kernel count).")
  app.run(main)
