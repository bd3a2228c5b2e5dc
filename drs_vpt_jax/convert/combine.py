"""Full DRS-VPT params from converted pretrained trees plus fresh init, with provenance.

Order of precedence (later wins): fresh init < MapAnything V1 < DINOv2 < Sonata.
  - MapAnything V1 fills the encoder (its fine-tuned DINOv2 copy), the trunk it shares with
    DRS-VPT, the DPT head, the per-view pose head and the scale head; and, as the starting point
    of new parts that mirror its own, `trunk/point_proj` <- `trunk/proj_embed`,
    `trunk/point_norm` <- `trunk/fusion_norm` and `scan_pose_head` <- `pose_head` (copies);
  - a DINOv2 tree, if given, replaces the encoder (the public weights instead of MapAnything's);
  - a Sonata tree fills `sonata` except its new `out_proj`, which stays fresh.
Everything else (gated fusion, scan head, pyramids, scale gate, damping) is fresh.
"""

from __future__ import annotations

from collections import Counter

from flax import traverse_util

from drs_vpt_jax.convert.sonata import NEW_PARAMS as SONATA_NEW

COPIES = {("trunk", "point_proj"): ("trunk", "proj_embed"),
          ("trunk", "point_norm"): ("trunk", "fusion_norm"),
          ("scan_pose_head",): ("pose_head",)}


def combine(fresh: dict, *, mapanything: dict | None = None, dinov2: dict | None = None,
            sonata: dict | None = None) -> tuple[dict, dict[str, str]]:
  """(params, {param path: where it came from}) from a fresh `params` tree and sources."""
  flat = traverse_util.flatten_dict(fresh)
  source = {p: "fresh" for p in flat}

  def overlay(tree, prefix, name, skip=()):
    for p, value in traverse_util.flatten_dict(tree).items():
      path = prefix + p
      if path not in flat:
        raise KeyError(f"{name}: {'/'.join(path)} is not a DRS-VPT param (config mismatch?)")
      if tuple(value.shape) != tuple(flat[path].shape):
        raise ValueError(f"{name}: {'/'.join(path)} has shape {tuple(value.shape)}, the model "
                         f"expects {tuple(flat[path].shape)}")
      if p not in skip:
        flat[path], source[path] = value, name

  if mapanything is not None:
    overlay(mapanything, (), "mapanything")
    for dst, src in COPIES.items():
      for path in [p for p in flat if p[:len(src)] == src]:
        target = dst + path[len(src):]
        flat[target] = flat[path]
        source[target] = f"mapanything (copy of {'/'.join(path)})"
  if dinov2 is not None:
    overlay(dinov2, ("encoder",), "dinov2")
  if sonata is not None:
    overlay(sonata, ("sonata",), "sonata", skip=SONATA_NEW)
  return traverse_util.unflatten_dict(flat), {"/".join(p): s for p, s in source.items()}


def summarize(params: dict, source: dict[str, str]) -> dict[str, int]:
  """Number of values per source (copies grouped under 'mapanything (copies)')."""
  totals: Counter = Counter()
  for path, value in traverse_util.flatten_dict(params, sep="/").items():
    name = source[path]
    totals["mapanything (copies)" if name.startswith("mapanything (copy") else name] += value.size
  return dict(totals)
