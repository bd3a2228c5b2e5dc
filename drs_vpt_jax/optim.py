"""Parameter groups by regex on '/'-joined param paths, and freezing.

A frozen group gets `optax.set_to_zero()`: its updates are zero and it carries no optimizer
state (no Adam moments), which is how DRS-VPT keeps DINOv2 fixed
(`DinoV2(frozen=True)` additionally stops gradients at the encoder output).
"""

from __future__ import annotations

import re
from typing import Any, Sequence

import jax
import optax

FROZEN = "frozen"


def param_path(path) -> str:
  """'a/b/c' for a jax tree path of dict keys / attributes / indices."""
  parts = []
  for k in path:
    parts.append(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))))
  return "/".join(parts)


def param_labels(params: Any, rules: Sequence[tuple[str, str]], default: str) -> Any:
  """Label each leaf with the first (regex, label) whose regex matches its path (re.search)."""
  compiled = [(re.compile(r), label) for r, label in rules]

  def label(path, _):
    p = param_path(path)
    return next((lab for rx, lab in compiled if rx.search(p)), default)

  return jax.tree_util.tree_map_with_path(label, params)


def with_frozen(tx: optax.GradientTransformation, params: Any,
                frozen: Sequence[str]) -> optax.GradientTransformation:
  """`tx` on every param except those whose path matches a regex in `frozen`."""
  labels = param_labels(params, [(r, FROZEN) for r in frozen], "train")
  return optax.multi_transform({"train": tx, FROZEN: optax.set_to_zero()}, labels)
