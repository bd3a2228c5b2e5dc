"""drs_vpt_jax: DRS-VPT (image-to-scan registration) in JAX/Flax.

`drs_vpt_jax.Registrar` (registrar.py) is the inference API; it is imported on first use so
that `import drs_vpt_jax` stays light.
"""

from drs_vpt_jax.utils import backends as _backends, strict as _strict

__version__ = "0.1.0"
_backends.skip_absent_tpu()  # before JAX starts its backends: no libtpu noise without a TPU
_strict.install()


def __getattr__(name: str):
  if name == "Registrar":
    from drs_vpt_jax.registrar import Registrar  # noqa: PLC0415
    return Registrar
  raise AttributeError(f"module 'drs_vpt_jax' has no attribute {name!r}")
