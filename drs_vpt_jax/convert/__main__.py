r"""Convert a pretrained checkpoint to Flax params.

  python -m drs_vpt_jax.convert dinov2 --src dinov2_vitl14_pretrain.pth --out weights/dinov2_l
  python -m drs_vpt_jax.convert dinov2 --src model.safetensors --out weights/mapanything_enc
  python -m drs_vpt_jax.convert sonata --src sonata.pth --out weights/sonata
  python -m drs_vpt_jax.convert mapanything --src model.safetensors --out weights/mapanything_v1
  python -m drs_vpt_jax.convert init --preset full --mapanything weights/mapanything_v1 \
      --sonata weights/sonata --out weights/drs_vpt_init

Writes OUT/params.msgpack and OUT/meta.json and prints what was converted; `init` builds the
whole DRS-VPT params (fresh where nothing was converted) and writes OUT/provenance.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from drs_vpt_jax.convert import dinov2
from drs_vpt_jax.convert.io import load_state_dict, save_params


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m drs_vpt_jax.convert", description=__doc__)
  sub = parser.add_subparsers(dest="model", required=True)
  p = sub.add_parser("dinov2", help="DINOv2 (torch hub .pth, HF, or MapAnything V1 encoder)")
  p.add_argument("--src", required=True, help=".pth / .pt / .bin / .safetensors")
  p.add_argument("--out", required=True, help="output directory")
  p = sub.add_parser("sonata", help="Sonata PTv3 encoder (sonata.pth)")
  p.add_argument("--src", required=True, help="sonata.pth (or a state dict .pth/.safetensors)")
  p.add_argument("--out", required=True, help="output directory")
  p = sub.add_parser("mapanything", help="MapAnything V1 (hub model.safetensors or training .pth)")
  p.add_argument("--src", required=True, help="model.safetensors or checkpoint .pth")
  p.add_argument("--out", required=True, help="output directory")
  p.add_argument("--preset", default="full", help="DRS-VPT preset whose shapes to fill")
  p = sub.add_parser("init", help="whole DRS-VPT params from converted parts + fresh init")
  p.add_argument("--preset", default="full")
  p.add_argument("--out", required=True)
  p.add_argument("--seed", type=int, default=0)
  for name in ("mapanything", "dinov2", "sonata"):
    p.add_argument(f"--{name}", help=f"directory written by `convert {name}`")
  args = parser.parse_args(argv)
  try:
    if args.model == "sonata":
      return _sonata(args)
    if args.model == "mapanything":
      return _mapanything(args)
    if args.model == "init":
      return _init(args)
    params, report = dinov2.convert(load_state_dict(args.src))
  except (FileNotFoundError, KeyError, ValueError, ImportError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  meta = {"model": "dinov2", "source": args.src, "layout": report.layout,
          "config": dataclasses.asdict(report.config), "num_params": report.num_params,
          "dropped": list(report.dropped)}
  path = save_params(args.out, params, meta)
  c = report.config
  print(f"DINOv2 width {c.width}, depth {c.depth}, heads {c.heads}, registers {c.registers}, "
        f"{'SwiGLU' if c.swiglu else 'GELU'} MLP {c.mlp_hidden}: {report.num_params:,} params "
        f"from the {report.layout} layout (dropped: {', '.join(report.dropped) or 'none'}; "
        f"{report.outside_scope} tensors outside the encoder left alone) -> {path}")
  return 0


def _sonata(args) -> int:
  from drs_vpt_jax.convert import sonata  # noqa: PLC0415 (imports the encoder)
  from drs_vpt_jax.models.ptv3 import PTv3Config  # noqa: PLC0415
  config = PTv3Config()
  if args.src.endswith((".pth", ".pt")):  # sonata.pth carries its constructor kwargs
    import torch  # noqa: PLC0415
    upstream = torch.load(args.src, map_location="cpu", weights_only=True).get("config")
    if isinstance(upstream, dict):
      config = sonata.config_from_checkpoint(upstream)
  params, count = sonata.convert(load_state_dict(args.src), config)
  config_json = dataclasses.asdict(config) | {"dtype": np.dtype(config.dtype).name}
  meta = {"model": "sonata", "source": args.src, "config": config_json,
          "num_converted": count, "dropped": ["embedding.mask_token"],
          "new": ["/".join(p) for p in sonata.NEW_PARAMS]}
  path = save_params(args.out, params, meta)
  print(f"Sonata: {count:,} params converted (mask_token dropped; out_proj "
        f"{config.upcast_channels}->{config.out_dim} initialised) -> {path}")
  return 0


def _mapanything(args) -> int:
  from drs_vpt_jax.convert import mapanything  # noqa: PLC0415
  from drs_vpt_jax.models import drs_vpt  # noqa: PLC0415
  config = drs_vpt.preset(args.preset)
  params, report = mapanything.convert(load_state_dict(args.src), drs_vpt.param_shapes(config),
                                       config.trunk)
  meta = {"model": "mapanything", "source": args.src, "preset": args.preset,
          "num_params": report.num_params, "num_tensors": report.num_tensors,
          "aliases_folded": report.aliases, "dropped": list(report.dropped)}
  path = save_params(args.out, params, meta)
  groups = sorted({k.split(".")[0] for k in report.dropped})
  print(f"MapAnything V1: {report.num_params:,} params from {report.num_tensors} tensors "
        f"({report.aliases} aliases folded; {len(report.dropped)} dropped: "
        f"{', '.join(groups)}) -> {path}")
  return 0


def _init(args) -> int:
  import json  # noqa: PLC0415
  import os  # noqa: PLC0415
  import jax  # noqa: PLC0415
  from drs_vpt_jax.convert import combine  # noqa: PLC0415
  from drs_vpt_jax.convert.io import load_params  # noqa: PLC0415
  from drs_vpt_jax.models import drs_vpt  # noqa: PLC0415
  fresh = drs_vpt.init_params(drs_vpt.preset(args.preset), jax.random.key(args.seed))["params"]
  sources = {name: load_params(getattr(args, name))[0]
             for name in ("mapanything", "dinov2", "sonata") if getattr(args, name)}
  params, provenance = combine.combine(jax.tree.map(np.asarray, fresh), **sources)
  totals = combine.summarize(params, provenance)
  path = save_params(args.out, params, {"model": "drs_vpt", "preset": args.preset,
                                        "seed": args.seed, "values_by_source": totals})
  with open(os.path.join(args.out, "provenance.json"), "w") as f:
    json.dump(provenance, f, indent=1)
  print("DRS-VPT " + args.preset + ": " + ", ".join(f"{n}: {v:,}" for n, v in totals.items())
        + f" -> {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
