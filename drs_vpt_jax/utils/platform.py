"""Platform-specific code chosen by the platform a program is compiled for.

`by_platform(*args, cpu=f, tpu=g, cuda=h, default=d)` calls the branch of that platform:
  - under a mesh (`jax.set_mesh`, as train.py and drs_vpt_jax.aot trace), the platform of the
    mesh's devices, read while tracing: only that branch is traced. This matters under
    autodiff: a `lax.cond` (what `platform_dependent` stages) saves the union of every
    branch's residuals, so an unused XLA attention branch would keep its [B, heads, T, S]
    logits alive in a TPU train step (measured: 18.4 GiB of temporaries on v5e);
  - without a mesh, `jax.lax.platform_dependent`: every branch is traced and the lowering
    keeps the one of the platform being compiled for (inference programs).
`jax.default_backend()` is never consulted: on a CPU host compiling for a TPU it says "cpu".
"""

from __future__ import annotations

from typing import Any, Callable

import jax


def mesh_platform() -> str | None:
  """The platform ("cpu", "tpu", "cuda", ...) of the mesh being traced under; None if none."""
  mesh = jax.sharding.get_abstract_mesh()
  if mesh.empty:
    return None
  platform = mesh.abstract_device.platform
  return "cuda" if platform == "gpu" else platform


def by_platform(*args: Any, default: Callable, **branches: Callable) -> Any:
  """branches[platform](*args) for the platform compiled for (module doc), else default."""
  platform = mesh_platform()
  if platform is None:
    return jax.lax.platform_dependent(*args, default=default, **branches)
  return branches.get(platform, default)(*args)


def cpu_kernel_or_reference(cpu: Callable, reference: Callable) -> Callable:
  """f(*args): `cpu` (a custom kernel) on CPU, `reference` elsewhere, with reference's
  derivatives in forward and reverse mode (a custom JVP whose rule is jax.jvp(reference)):
  only evaluations that are not differentiated run the kernel."""
  @jax.custom_jvp
  def f(*args):
    return by_platform(*args, cpu=cpu, default=reference)

  f.defjvp(lambda primals, tangents: jax.jvp(reference, primals, tangents))
  return f
