"""Reading PyTorch-side checkpoints into flat {name: np.ndarray} dicts.

`.safetensors` is read with the `safetensors` NumPy API (no torch). `.pth`/`.pt`/`.bin` need
torch (the `torch` extra) and are loaded with weights_only=True; a training checkpoint's
state dict under "model" (or "state_dict") is unwrapped.
"""

from __future__ import annotations

import os
from typing import Callable

import numpy as np

from drs_vpt_jax.utils.tree import Path


def load_state_dict(path: str) -> dict[str, np.ndarray]:
  """Flat tensor dict of a .safetensors or torch .pth/.pt/.bin file, as float32/int NumPy."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"checkpoint not found: {path}")
  if path.endswith(".safetensors"):
    from safetensors.numpy import load_file  # noqa: PLC0415
    return dict(load_file(path))
  if path.endswith((".pth", ".pt", ".bin")):
    try:
      import torch  # noqa: PLC0415
    except ImportError as e:
      raise ImportError(f"reading {path} needs torch: pip install 'drs_vpt_jax[torch]'") from e
    obj = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("model", "state_dict"):
      if isinstance(obj, dict) and isinstance(obj.get(key), dict):
        obj = obj[key]
    if not isinstance(obj, dict):
      raise ValueError(f"{path} holds a {type(obj).__name__}, not a state dict")
    return {k: v.detach().float().numpy() if v.is_floating_point() else v.numpy()
            for k, v in obj.items() if hasattr(v, "numpy")}
  raise ValueError(f"unsupported checkpoint format {path!r}: expected .safetensors, .pth, .pt, .bin")


class KeyAccountant:
  """Hands out source tensors by name and proves every one was used or deliberately dropped."""

  def __init__(self, tensors: dict[str, np.ndarray], dropped: tuple[str, ...] = ()):
    self.tensors = tensors
    self.dropped = tuple(k for k in dropped if k in tensors)
    self.used: set[str] = set()
    self.missing: list[str] = []

  def take(self, name: str) -> np.ndarray | None:
    if name not in self.tensors:
      self.missing.append(name)
      return None
    if name in self.used:
      raise ValueError(f"source tensor {name!r} used twice")
    self.used.add(name)
    return np.asarray(self.tensors[name])

  def check(self, what: str) -> None:
    unexpected = sorted(set(self.tensors) - self.used - set(self.dropped))
    if self.missing or unexpected:
      raise KeyError(f"{what}: missing source tensors {self.missing[:20]}"
                     f"{' ...' if len(self.missing) > 20 else ''}; unexpected source tensors "
                     f"{unexpected[:20]}{' ...' if len(unexpected) > 20 else ''}")


def fill(rules: dict[Path, tuple[str | tuple[str, ...], Callable]], accountant: KeyAccountant,
         shapes: dict[Path, tuple[int, ...]], what: str, new: tuple[Path, ...] = ()
         ) -> dict[Path, np.ndarray]:
  """Flax path -> float32 value by `rules` (path -> (source name, fn), or a tuple of names whose
  converted values are stacked along a new leading axis, for nn.scan'ed layers).

  Raises on a wrong shape, on source tensors missing or left over, and on params in `shapes`
  that no rule filled (except `new` ones, which keep their fresh initialisation).
  """
  unknown = sorted("/".join(p) for p in rules if p not in shapes)
  if unknown:
    raise KeyError(f"{what}: the model has no params {unknown[:10]}: config mismatch?")
  flat = {}
  for path, (source, fn) in rules.items():
    names = source if isinstance(source, tuple) else (source,)
    values = [accountant.take(n) for n in names]
    if any(v is None for v in values):
      continue
    value = np.stack([fn(v) for v in values]) if isinstance(source, tuple) else fn(values[0])
    value = np.asarray(value, np.float32)
    if value.shape != tuple(shapes[path]):
      raise ValueError(f"{names[0]}: shape {value.shape} after conversion, Flax param "
                       f"{'/'.join(path)} expects {tuple(shapes[path])}")
    flat[path] = value
  accountant.check(what)
  unfilled = sorted("/".join(p) for p in set(shapes) - set(flat) - set(new))
  if unfilled:
    raise KeyError(f"{what}: Flax params not filled: {unfilled}")
  return flat


def save_params(out_dir: str, params: dict, meta: dict) -> str:
  """Write params as DIR/params.msgpack (flax.serialization) and meta as DIR/meta.json."""
  import json  # noqa: PLC0415
  from flax import serialization  # noqa: PLC0415
  os.makedirs(out_dir, exist_ok=True)
  path = os.path.join(out_dir, "params.msgpack")
  with open(path, "wb") as f:
    f.write(serialization.msgpack_serialize(params))
  with open(os.path.join(out_dir, "meta.json"), "w") as f:
    json.dump(meta, f, indent=2)
  return path


def load_params(out_dir: str) -> tuple[dict, dict]:
  """Inverse of `save_params`: (params, meta)."""
  import json  # noqa: PLC0415
  from flax import serialization  # noqa: PLC0415
  path = os.path.join(out_dir, "params.msgpack")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"no converted params at {path}")
  with open(path, "rb") as f:
    params = serialization.msgpack_restore(f.read())
  with open(os.path.join(out_dir, "meta.json")) as f:
    return params, json.load(f)
