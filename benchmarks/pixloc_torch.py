"""A PyTorch implementation of one PixLoc-style Gauss-Newton iteration, for side-by-side timing.

Written for this benchmark from PixLoc's published algorithm (reference note A3-A7): bilinear
grid_sample (align_corners=True) of features and confidence, image gradients by +-1 px central
differences (4 extra samples), the full N x D x 6 Jacobian, H and g by einsum, Cauchy IRLS
weights, and a Cholesky solve. It is the workload the 55 ms PixLoc figure measures.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _sample(fmap: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
  """fmap [B, C, H, W], uv [B, N, 2] pixels -> [B, N, C]."""
  h, w = fmap.shape[-2:]
  grid = torch.stack([uv[..., 0] / (w - 1), uv[..., 1] / (h - 1)], -1) * 2 - 1
  out = F.grid_sample(fmap, grid.clamp(-2, 2)[:, None], mode="bilinear", align_corners=True,
                      padding_mode="zeros")
  return out[:, :, 0].transpose(1, 2)


def _skew(v: torch.Tensor) -> torch.Tensor:
  o = torch.zeros_like(v[..., 0])
  x, y, z = v.unbind(-1)
  return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(v.shape[:-1] + (3, 3))


def gn_iteration(R, t, points, f_ref, w_ref, fmap, wmap, K, pad: int = 2):
  """One iteration. R [B,3,3], t [B,3], points [B,N,3], f_ref [B,N,D], w_ref [B,N],
  fmap [B,D,H,W], wmap [B,1,H,W], K [B,3,3]. Returns updated (R, t)."""
  h, w = fmap.shape[-2:]
  p = points @ R.transpose(1, 2) + t[:, None]
  z = p[..., 2].clamp(min=1e-3)
  fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
  uv = torch.stack([p[..., 0] / z * fx + cx, p[..., 1] / z * fy + cy], -1)
  valid = ((p[..., 2] > 1e-3) & (uv[..., 0] >= pad) & (uv[..., 0] <= w - 1 - pad)
           & (uv[..., 1] >= pad) & (uv[..., 1] <= h - 1 - pad))
  f_q = _sample(fmap, uv)
  dx, dy = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
  grad = torch.stack([(_sample(fmap, uv + dx) - _sample(fmap, uv - dx)) / 2,
                      (_sample(fmap, uv + dy) - _sample(fmap, uv - dy)) / 2], -1)  # [B,N,D,2]
  w_q = _sample(wmap, uv)[..., 0]
  res = f_q - f_ref
  zero = torch.zeros_like(z)
  J_proj = torch.stack([fx / z, zero, -fx * p[..., 0] / z**2,
                        zero, fy / z, -fy * p[..., 1] / z**2], -1).reshape(p.shape[:-1] + (2, 3))
  J_pose = torch.cat([torch.eye(3).expand(p.shape[:-1] + (3, 3)), -_skew(p)], -1)
  J = grad @ (J_proj @ J_pose)  # [B, N, D, 6]
  weights = valid.float() * w_ref * w_q / (1 + 50 * (res**2).sum(-1))
  g = torch.einsum("bnd,bndk,bn->bk", res, J, weights)
  H = torch.einsum("bndk,bndl,bn->bkl", J, J, weights)
  H = H + 1e-6 * torch.eye(6)  # PixLoc's GN mode: lambda = 0 with its 1e-6 floor
  delta = -torch.cholesky_solve(g[..., None], torch.linalg.cholesky(H))[..., 0]
  dt, dw = delta[:, :3], delta[:, 3:]
  theta = dw.norm(dim=-1, keepdim=True).clamp(min=1e-12)
  k = _skew(dw / theta)
  s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
  dR = torch.eye(3) + s * k + (1 - c) * (k @ k)
  return dR @ R, (dR @ t[..., None])[..., 0] + dt
