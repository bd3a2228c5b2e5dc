"""drs_vpt_jax: DRS-VPT (image-to-scan registration) in JAX/Flax."""

__version__ = "0.1.0"
