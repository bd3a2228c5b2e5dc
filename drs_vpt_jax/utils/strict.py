"""Deprecations of the libraries this package calls, raised as errors where the env asks.

DRS_VPT_JAX_STRICT_DEPRECATIONS=1 (set by `make device-check`) turns every DeprecationWarning
attributed to this package's code (a deprecated JAX, Flax or optax API called from here) into
an error, so a dry run with the newest JAX here fails where a newer JAX on an accelerator
would have removed the API.
"""

import os
import warnings


def install() -> None:
  if os.environ.get("DRS_VPT_JAX_STRICT_DEPRECATIONS", "") not in ("", "0"):
    warnings.filterwarnings("error", category=DeprecationWarning,
                            module=r"(drs_vpt_jax|__main__|device_learn|device_model)(\..*)?$")
