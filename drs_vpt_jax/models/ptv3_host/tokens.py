"""The trunk's point tokens: a uniform subsample of the level-0 voxels along one curve.

The voxels, in the order of one space-filling curve (Hilbert by default: consecutive positions
are always grid neighbours, so a stretch of the curve is a compact patch of space), are cut
into T equal stretches; the voxel in the middle of stretch j is token j. Every voxel records
its stretch, which is how the gated fusion gives each voxel its token's context feature.
Clouds with at most T voxels use every voxel as a token; the rest of the T slots are padding.
"""

from __future__ import annotations

import numpy as np

from drs_vpt_jax.models.ptv3_host.structure import CloudStructure


def point_tokens(structure: CloudStructure, num_tokens: int, cap: int, order: str = "hilbert"
                 ) -> dict[str, np.ndarray]:
  """Static-shape token tables for a level-0 cap:

  token_voxel [T] int32: voxel of each token (sentinel `cap`: the zero row);
  token_valid [T] bool; voxel_token [cap] int32: token of each voxel (sentinel T on padding).
  """
  curve = structure.curve(order)
  n = len(curve)
  if n > cap:
    raise ValueError(f"{n} voxels exceed the level-0 cap {cap}")
  t = min(n, num_tokens)
  start = (np.arange(t + 1) * n) // t
  token_voxel = np.full(num_tokens, cap, np.int32)
  token_voxel[:t] = curve[(start[:-1] + start[1:] - 1) // 2]
  voxel_token = np.full(cap, num_tokens, np.int32)
  voxel_token[curve] = np.searchsorted(start, np.arange(n), side="right") - 1
  return {"token_voxel": token_voxel, "token_valid": np.arange(num_tokens) < t,
          "voxel_token": voxel_token}
