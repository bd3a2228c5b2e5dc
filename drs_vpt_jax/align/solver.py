"""The damped Gauss-Newton step for one 6-dof pose, and PixLoc's learned damping.

The system is solved in Jacobi-scaled form: with S = diag(H)^(-1/2), Hn = S H S has a unit
diagonal, Marquardt damping lambda * diag(H) becomes lambda * I, and xi = -S (Hn + diag(lambda))^-1 S g.
This is algebraically PixLoc's H + diag(lambda * diag(H)) and keeps float32 Cholesky accurate
when translation and rotation columns differ in scale by orders of magnitude. PixLoc's
absolute floor of 1e-6 on the damping is replaced by an explicit singularity test.

The step fails (xi = 0, ok = False) when H has a zero or non-finite diagonal, when the undamped
scaled H is numerically singular (smallest Cholesky pivot^2 <= rcond, i.e. the data do not
constrain some direction of the pose), or when the step is not finite. Failing inputs are
replaced by the identity before factorising, so no NaN reaches values or gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

LOG10_DAMPING_RANGE = (-6.0, 5.0)  # PixLoc's DampingNet: lambda = 10^(-6 + 11 sigmoid(theta))


def damping_from_logit(theta: Array, log10_range: tuple[float, float] = LOG10_DAMPING_RANGE
                       ) -> Array:
  """Learned per-parameter damping lambda [..., 6] from an unconstrained theta [..., 6].

  theta = 0 gives 10^-0.5 = 0.316 (PixLoc's initial value).
  """
  lo, hi = log10_range
  return 10.0**(lo + (hi - lo) * jax.nn.sigmoid(theta))


def _cholesky_solve(M: Array, b: Array) -> Array:
  L = jnp.linalg.cholesky(M)
  y = jax.scipy.linalg.solve_triangular(L, b, lower=True)
  return jax.scipy.linalg.solve_triangular(L.T, y, lower=False)


def damped_step(H: Array, g: Array, damping: Array | float = 0.0, rcond: float = 1e-6
                ) -> tuple[Array, Array]:
  """Solve (H + diag(lambda * diag(H))) xi = -g for one element.

  H [6, 6], g [6], damping lambda scalar or [6] (>= 0). Returns xi [6] and ok (bool []).
  """
  diag = jnp.diagonal(H)
  finite = jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(g))
  diag_ok = finite & jnp.all(diag > jnp.finfo(H.dtype).tiny) & jnp.all(jnp.isfinite(diag))
  s = jnp.where(diag_ok, jax.lax.rsqrt(jnp.where(diag_ok, diag, 1.0)), 1.0)
  eye = jnp.eye(6, dtype=H.dtype)
  Hn = jnp.where(diag_ok, s[:, None] * H * s[None, :], eye)
  gn = jnp.where(diag_ok, s * g, 0.0)

  # Singularity of the data term, judged on the undamped scaled system.
  pivots = jnp.diagonal(jnp.linalg.cholesky(jax.lax.stop_gradient(Hn)))
  well_posed = diag_ok & jnp.all(jnp.isfinite(pivots)) & jnp.all(pivots**2 > rcond)

  lam = jnp.broadcast_to(jnp.asarray(damping, H.dtype), (6,))
  system = jnp.where(well_posed, Hn + jnp.diag(lam), eye)
  xi = -s * _cholesky_solve(system, jnp.where(well_posed, gn, 0.0))
  ok = well_posed & jnp.all(jnp.isfinite(xi))
  return jnp.where(ok, xi, 0.0), ok
