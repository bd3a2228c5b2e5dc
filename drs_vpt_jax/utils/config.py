"""Frozen config dataclasses updated from nested dicts (ml_collections configs, CLI overrides)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp


def replace_nested(obj: Any, overrides: Mapping) -> Any:
  """`obj` (a dataclass) with `overrides` applied; nested dataclasses take nested dicts.

  Lists become tuples, a string for a field named `dtype` becomes a jnp dtype, and an unknown
  key raises a TypeError naming it (a typo in a config never passes silently).
  """
  if hasattr(overrides, "to_dict"):
    overrides = overrides.to_dict()
  fields = {f.name for f in dataclasses.fields(obj)}
  changes = {}
  for key, value in overrides.items():
    if key not in fields:
      raise TypeError(f"{type(obj).__name__} has no field {key!r} (fields: {sorted(fields)})")
    current = getattr(obj, key)
    if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
      value = replace_nested(current, value)
    elif isinstance(value, list):
      value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
    elif key == "dtype" and isinstance(value, str):
      value = jnp.dtype(value)
    changes[key] = value
  return dataclasses.replace(obj, **changes)
