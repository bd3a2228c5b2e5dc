"""Robust kernels rho(s) of the squared residual norm s = |r|^2, with IRLS weights rho'(s).

All kernels are normalised so that rho(s) ~ s and rho'(s) ~ 1 near s = 0; the IRLS weight
rho'(s) multiplies each point's row in H = J^T W J and g = J^T W r.

Barron's general loss with shape alpha and scale c, in that normalisation:
  rho(s) = 2 c^2 |alpha - 2| / alpha * ((s / c^2 / |alpha - 2| + 1)^(alpha / 2) - 1)
  rho'(s) = (s / c^2 / |alpha - 2| + 1)^(alpha / 2 - 1)
alpha = 2 is least squares, alpha = 0 the Cauchy/Lorentzian limit
rho(s) = 2 c^2 log(1 + s / (2 c^2)), rho'(s) = 1 / (1 + s / (2 c^2)) (PixLoc's
scaled_barron(0, 0.1) gives 1 / (1 + 50 s)), alpha = 1 the pseudo-Huber.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class RobustKernel:
  """A robust penalty: `kernel(s)` returns (rho(s), rho'(s)).

  name: 'l2' | 'cauchy' | 'barron' | 'huber'. scale: c for Cauchy/Barron, the threshold on |r|
  for Huber. alpha: Barron's shape (ignored by the others).
  """
  name: str = "cauchy"
  scale: float = 0.1
  alpha: float = 0.0

  def __post_init__(self):
    if self.name not in ("l2", "cauchy", "barron", "huber"):
      raise ValueError(f"robust kernel name must be l2, cauchy, barron or huber, got {self.name!r}")
    if self.scale <= 0:
      raise ValueError(f"robust kernel scale must be > 0, got {self.scale}")

  def __call__(self, s: Array) -> tuple[Array, Array]:
    if self.name == "l2":
      return s, jnp.ones_like(s)
    if self.name == "huber":
      return _huber(s, self.scale)
    alpha = 0.0 if self.name == "cauchy" else self.alpha
    return _barron(s, alpha, self.scale)


def _barron(s: Array, alpha: float, c: float) -> tuple[Array, Array]:
  c2 = c * c
  if alpha == 2.0:
    return s, jnp.ones_like(s)
  if alpha == 0.0:
    x = s / (2 * c2)
    return 2 * c2 * jnp.log1p(x), 1.0 / (1.0 + x)
  b = max(abs(alpha - 2.0), 1e-7)
  a = alpha if abs(alpha) > 1e-7 else 1e-7
  base = s / (c2 * b) + 1.0
  return 2 * c2 * b / a * (base**(a / 2) - 1.0), base**(a / 2 - 1.0)


def _huber(s: Array, delta: float) -> tuple[Array, Array]:
  d2 = delta * delta
  inlier = s <= d2
  root = jnp.sqrt(jnp.where(inlier, d2, s))  # safe: >= delta on the branch that uses it
  rho = jnp.where(inlier, s, 2 * delta * root - d2)
  return rho, jnp.where(inlier, 1.0, delta / root)
