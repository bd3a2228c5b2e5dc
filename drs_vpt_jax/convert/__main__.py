r"""Convert a pretrained checkpoint to Flax params.

  python -m drs_vpt_jax.convert dinov2 --src dinov2_vitl14_pretrain.pth --out weights/dinov2_l
  python -m drs_vpt_jax.convert dinov2 --src model.safetensors --out weights/mapanything_enc
  python -m drs_vpt_jax.convert sonata --src sonata.pth --out weights/sonata

Writes OUT/params.msgpack and OUT/meta.json and prints what was converted.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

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
  args = parser.parse_args(argv)
  try:
    if args.model == "sonata":
      return _sonata(args)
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
  import numpy as np  # noqa: PLC0415
  config_json = dataclasses.asdict(config) | {"dtype": np.dtype(config.dtype).name}
  meta = {"model": "sonata", "source": args.src, "config": config_json,
          "num_converted": count, "dropped": ["embedding.mask_token"],
          "new": ["/".join(p) for p in sonata.NEW_PARAMS]}
  path = save_params(args.out, params, meta)
  print(f"Sonata: {count:,} params converted (mask_token dropped; out_proj "
        f"{config.upcast_channels}->{config.out_dim} initialised) -> {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
