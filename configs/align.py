r"""Direct image-scan alignment settings (paper: "Unrolled Direct Image-Scan Alignment").

  python -m drs_vpt_jax.align.demo --config=configs/align.py --config.align.num_iters=10

The model and training configs reuse `get_config().align` / `.reprojection_loss`; fields map
one to one onto `drs_vpt_jax.align.AlignConfig` and `ReprojectionLossConfig`
(`drs_vpt_jax.align.configs_from_dict`).
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  del arg
  c = ml_collections.ConfigDict()
  c.align = dict(
      num_iters=5,  # per level, coarse to fine
      robust=dict(name="cauchy", scale=0.1, alpha=0.0),  # PixLoc's scaled_barron(0, 0.1)
      border=2.0,
      min_depth=1e-3,
      min_points=10,
      rcond=1e-6,
      normalize_features=True,
      detach_between_levels=True,
      remat=False,
      # Points per block of the normal equations; unset: 1024 on CPU, one block on GPU/TPU.
      chunk_size=ml_collections.config_dict.placeholder(int),
      batch_mode="vmap",  # or "map": sequential, faster on a single-threaded CPU
  )
  c.reprojection_loss = dict(clamp=50.0, gate=True, success_factor=3.0, min_points=10)
  # The synthetic demo problem (drs_vpt_jax/align/demo.py).
  c.demo = dict(seed=0, points=5000, dim=24, height=392, width=518, rot_deg=5.0, trans_m=0.8)
  return c
