r"""Which operations a training step's device time goes to: XLA's own profile, by part and kind.

  python benchmarks/step_profile.py [--config configs/mix.py:synthetic] [--steps 4]
      [--set data.pipeline.batch_size=4 ...] [--top 25]

Compiles the config's train step (benchmarks/step_parts.py's), runs `--steps` steps under
`jax.profiler.trace` and reads the per-operation events of the XLA:CPU thunk executor from its
Perfetto trace. Each executed HLO operation is attributed, through its `op_name` metadata in
the compiled module (the JAX name stack: Flax module path, and `transpose(jvp(...))` where it
is the backward), to
  - a part: the first of PARTS whose module name appears in the name stack (else "other");
  - a pass: "backward" (transposed) or "forward";
  - a kind: the HLO opcode, a fusion by its fused computation's heaviest opcode (gather,
    scatter, dot, convolution, reduce, ...), a custom call by its target.
Per step, milliseconds summed over threads (the two cores of the VM overlap thunks, so the sum
can exceed the wall time), by part x pass and by kind, the `--top` operations with their
name stack, and the step's wall time. Prints JSON. Numbers are for the machine that ran it.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import platform
import re
import tempfile
import time

from train import load_config  # benchmarks/train.py, next to this script

# Name-stack elements of the model's parts (Flax module names and methods, and the named scopes
# "refine", "loss" and "optimizer" of align/refine.py, losses.py and train.py), tested in order.
PARTS = (("optimizer", ("optimizer",)), ("refine", ("refine",)), ("loss", ("loss",)),
         ("encoder", ("_encode_images",)), ("sonata", ("_encode_scan",)),
         ("point_pyramid", ("point_pyramid",)), ("image_heads", ("_image_heads",)),
         ("scan_heads", ("scan_head", "scan_pose_head", "fusion", "scale_head")),
         ("trunk", ("trunk",)))
KINDS = ("custom-call", "scatter", "gather", "dot", "convolution", "sort", "reduce-window",
         "reduce", "dynamic-update-slice", "dynamic-slice", "concatenate", "transpose",
         "select-and-scatter")


INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = [^=]*? ([\w\-]+)\(")
COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$")


def parse_module(hlo: str) -> tuple[dict[str, dict], dict[str, list[str]]]:
  """Of a compiled module's text: {instruction name: {opcode, op_name, calls, target}} of every
  instruction (names are unique in a module), and {computation name: its opcodes}."""
  instructions, computations, current = {}, {}, None
  for line in hlo.splitlines():
    head = COMPUTATION.match(line)
    if head:
      current = computations.setdefault(head.group(1), [])
      continue
    m = INSTRUCTION.match(line)
    if not m:
      continue
    if current is not None:
      current.append(m.group(2))
    instructions[m.group(1)] = {"opcode": m.group(2),
                                "op_name": _attribute(r'op_name="([^"]*)"', line) or "",
                                "calls": _attribute(r"calls=%?([\w.\-]+)", line),
                                "target": _attribute(r'custom_call_target="([^"]*)"', line)}
  return instructions, computations


def _attribute(pattern: str, line: str) -> str | None:
  found = re.search(pattern, line)
  return found.group(1) if found else None


def _element(name: str, stack: str) -> bool:
  """Whether `name` is one element of the name stack ("a/jvp(name)/b", "M.name/b", ...)."""
  return re.search(rf"(?:^|[/(.]){re.escape(name)}(?:[/)]|$)", stack) is not None


def classify(info: dict, computations: dict[str, list[str]]) -> tuple[str, str, str]:
  """(part, pass, kind) of one instruction (module docstring)."""
  stack = info["op_name"]
  part = next((p for p, keys in PARTS if any(_element(k, stack) for k in keys)), "other")
  phase = "backward" if "transpose(" in stack else "forward"
  kind = info["opcode"]
  if kind == "custom-call":
    kind = f"custom-call {info['target']}"
  elif kind == "fusion" or info["calls"]:
    inner = computations.get(info["calls"] or "", [])
    kind = "fusion: " + next((k for k in KINDS if k in inner), "elementwise")
  return part, phase, kind


def _events(trace_dir: str) -> list[dict]:
  (path,) = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
  with gzip.open(path) as f:
    data = json.load(f)
  events = data["traceEvents"] if isinstance(data, dict) else data
  return [e for e in events if e.get("ph") == "X" and "hlo_op" in e.get("args", {})]


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--config", default="configs/mix.py:synthetic")
  parser.add_argument("--steps", type=int, default=4)
  parser.add_argument("--set", nargs="*", default=[], help="config overrides a.b=value")
  parser.add_argument("--top", type=int, default=25)
  args = parser.parse_args()

  import jax
  from drs_vpt_jax import train
  from drs_vpt_jax.models import drs_vpt
  from step_parts import train_step  # next to this script
  cfg = load_config(args.config, args.set)
  model_config = drs_vpt.preset(cfg.model.preset, cfg.model.overrides.to_dict())
  model = drs_vpt.DRSVPT(model_config)
  data, _ = train.build_pipelines(cfg, model_config)
  it = iter(data)
  batches = [jax.tree.map(jax.numpy.asarray, next(it)) for _ in range(args.steps + 1)]
  params = drs_vpt.init_params(model_config, jax.random.key(0))["params"]
  step, state = train_step(cfg, model, params)
  compiled = step.lower(state, batches[0]).compile()  # run as compiled: one compile
  instructions, computations = parse_module(compiled.as_text())
  state, _ = compiled(state, batches[0])
  jax.block_until_ready(state)
  with tempfile.TemporaryDirectory() as trace_dir:
    start = time.perf_counter()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
      for b in batches[1:]:
        state, _ = compiled(state, b)
        jax.block_until_ready(state)
    wall = (time.perf_counter() - start) / args.steps
    events = _events(trace_dir)

  by_part, by_kind, by_op = (collections.Counter() for _ in range(3))
  stacks = {}
  for e in events:
    info = instructions.get(e["args"]["hlo_op"])
    if info is None:  # an event of another module (e.g. a host transfer's)
      continue
    part, phase, kind = classify(info, computations)
    ms = e["dur"] / 1e3 / args.steps
    by_part[f"{part} / {phase}"] += ms
    by_kind[kind] += ms
    by_op[e["args"]["hlo_op"]] += ms
    stacks[e["args"]["hlo_op"]] = (kind, info["op_name"][-160:])
  r = lambda c: {k: round(v, 2) for k, v in c.most_common()}
  print(json.dumps({
      "benchmark": "step_profile", "date": time.strftime("%Y-%m-%d"), "config": args.config,
      "overrides": args.set, "machine": f"{platform.processor() or platform.machine()}, "
      f"{os.cpu_count()} cores", "batch_size": cfg.data.pipeline.batch_size,
      "step_wall_ms": round(1e3 * wall, 1), "ops_ms_summed": round(sum(by_op.values()), 1),
      "ms_by_part_and_pass": r(by_part), "ms_by_kind": r(by_kind),
      "top_ops": [{"op": k, "ms": round(v, 2), "kind": stacks[k][0], "name_stack": stacks[k][1]}
                  for k, v in by_op.most_common(args.top)]}, indent=1))


if __name__ == "__main__":
  main()
