r"""Convert a pretrained checkpoint to Flax params.

  python -m drs_vpt_jax.convert dinov2 --src dinov2_vitl14_pretrain.pth --out weights/dinov2_l
  python -m drs_vpt_jax.convert dinov2 --src model.safetensors --out weights/mapanything_enc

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
  args = parser.parse_args(argv)
  try:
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


if __name__ == "__main__":
  sys.exit(main())
