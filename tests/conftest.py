"""Test set-up: CPU only, a persistent compile cache, and a float64 helper."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir",
                  os.path.expanduser(os.environ.get("DRS_VPT_JAX_CACHE", "~/.cache/drs_vpt_jax/xla")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
