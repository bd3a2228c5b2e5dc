"""PyTorch / safetensors checkpoints -> Flax params (`python -m drs_vpt_jax.convert ...`)."""
