"""What the config-file entry points (train, evaluate, the alignment demo) share on the
command line: `--help` that lists the config's fields and exits 0, and quiet logs by default."""

from __future__ import annotations

import importlib.util
import os
import sys
from typing import Any, Callable, Sequence

HELP_FLAGS = ("--help", "-h", "-?")


def config_spec(argv: Sequence[str], default: str) -> str:
  """The value of --config in argv (`--config=X` or `--config X`), else `default`."""
  for i, arg in enumerate(argv):
    if arg.startswith("--config="):
      return arg.split("=", 1)[1]
    if arg == "--config" and i + 1 < len(argv):
      return argv[i + 1]
  return default


PROJECT_CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))), "configs")  # the checkout's configs/ (an editable install)


def resolve_config(spec: str) -> str:
  """`path.py[:arg]` with a relative path that is not in the working directory looked up in
  the project's configs/ folder (`configs/mix.py` or `mix.py`); unchanged if it is found here
  or nowhere (load_config then names it)."""
  path, colon, arg = spec.partition(":")
  if os.path.isfile(path) or os.path.isabs(path):
    return spec
  rest = path[len("configs/"):] if path.startswith("configs/") else path
  candidate = os.path.join(PROJECT_CONFIGS, rest)
  return candidate + colon + arg if os.path.isfile(candidate) else spec


def load_config(spec: str) -> Any:
  """`path.py[:arg]` -> get_config(arg) of that file, as ml_collections' config_flags loads it."""
  path, _, arg = resolve_config(spec).partition(":")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"--config: no config file {path} in {os.getcwd()} nor in the "
                            f"project's {PROJECT_CONFIGS}")
  module_spec = importlib.util.spec_from_file_location("_config_for_help", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  return module.get_config(arg) if arg else module.get_config()


def config_fields(cfg: Any, prefix: str = "--config") -> list[str]:
  """`--config.a.b=value` for every leaf of a (nested) ml_collections config, in its order."""
  lines = []
  for key, value in cfg.items():
    name = f"{prefix}.{key}"
    if hasattr(value, "items") and len(value):
      lines += config_fields(value, name)
    else:
      lines.append(f"{name}={value!r}".replace("'", '"'))
  return lines


def config_help(doc: str, spec: str, flags_help: str, example: str) -> str:
  """The module doc, the fields of config `spec` with their values, other flags, an example."""
  fields = "\n".join(f"  {line}" for line in config_fields(load_config(spec)))
  return (f"{doc.strip()}\n\nConfig {spec}: every field, with its value (override any with "
          f"--config.<field>=<value>):\n{fields}\n\nOther flags:\n{flags_help.rstrip()}\n"
          "  --verbosity=0            show INFO logs (Orbax, absl); quiet by default\n"
          "  --helpfull               every absl flag\n\n"
          f"Example:\n  {example}\n")


def _without_config(argv: Sequence[str]) -> list[str]:
  """argv without its --config (either form); the config's field overrides stay."""
  out, skip = [], False
  for i, arg in enumerate(argv):
    if skip:
      skip = False
    elif arg == "--config" and i + 1 < len(argv):
      skip = True
    elif not arg.startswith("--config="):
      out.append(arg)
  return out


def run(main: Callable[[list[str]], Any], doc: str, default_config: str, flags_help: str,
        example: str) -> None:
  """absl's app.run(main), except that --help/-h prints `config_help` and exits 0 (absl's
  own --help exits 1 and does not show the config)."""
  argv = sys.argv[1:]
  spec = config_spec(argv, default_config)
  resolved = resolve_config(spec)
  if resolved != spec:  # absl's config flag reads the path as given: hand it the one found
    print(f"--config: {spec.partition(':')[0]} is not in {os.getcwd()}; using "
          f"{resolved.partition(':')[0]}", file=sys.stderr)
    sys.argv = [sys.argv[0], f"--config={resolved}"] + _without_config(argv)
    argv = sys.argv[1:]
  if any(arg in HELP_FLAGS for arg in argv):
    try:
      print(config_help(doc, config_spec(argv, default_config), flags_help, example))
    except (FileNotFoundError, ValueError) as e:
      print(f"error: {e}", file=sys.stderr)
      sys.exit(2)
    sys.exit(0)
  from absl import app  # noqa: PLC0415
  app.run(main)


def quiet_logs() -> None:
  """Warnings and errors only from absl-logging libraries (Orbax logs each save and restore
  at INFO), unless the user asked with --verbosity."""
  from absl import flags, logging  # noqa: PLC0415
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
