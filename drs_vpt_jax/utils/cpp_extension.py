"""C++ sources of XLA FFI handlers, compiled into shared libraries on first use.

`load(source)` compiles `source` with the machine's C++ compiler (`$CXX`, else c++ or g++:
Debian's g++ package on a fresh machine) against jaxlib's FFI headers and the headers beside
it, and returns the loaded library; `register_cpu_targets` also registers its handlers with
XLA, or warns once and returns False where it cannot be built (callers then use XLA's ops).
Libraries are cached under `$DRS_VPT_JAX_FFI_CACHE` (default ~/.cache/drs_vpt_jax/ffi), keyed
by the source and the headers beside it, the compiler's version, the flags, jaxlib's version
and the CPU's model and feature flags (the code is built for the host CPU, -march=native), so a changed source or
toolchain rebuilds, and two processes building at once both end with a whole file (each
writes its own temporary file and renames it into place). $DRS_VPT_JAX_FFI=0 turns the
handlers off.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings

KERNELS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "kernels")
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno",
         "-fopenmp-simd")


class BuildError(RuntimeError):
  """No C++ compiler, or it failed (the message carries its output)."""


def compiler() -> str:
  """The C++ compiler: $CXX, else c++ or g++ on PATH."""
  for name in (os.environ.get("CXX"), "c++", "g++"):
    found = shutil.which(name) if name else None
    if found:
      return found
  raise BuildError("no C++ compiler found (set $CXX, or install one: apt-get install g++)")


def _cpu_model() -> str:
  """The host CPU's model and feature flags (-march=native code runs only where they hold)."""
  keys = ("model name", "flags", "Features", "CPU implementer", "CPU part")
  try:
    with open("/proc/cpuinfo") as f:
      lines = {line.split(":")[0].strip(): line for line in f if line.startswith(keys)}
  except OSError:
    return platform.processor() + platform.machine()
  return "".join(lines.values()) + platform.machine()


@functools.cache
def _toolchain_key(cxx: str) -> str:
  import jaxlib
  version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
  return "\n".join([version, " ".join(FLAGS), jaxlib.__version__, _cpu_model()])


def library_path(source: str, cxx: str) -> str:
  """Where the library built from `source` by compiler `cxx` is cached (it may not exist yet)."""
  digest = hashlib.sha256(_toolchain_key(cxx).encode())
  for path in [source] + sorted(glob.glob(os.path.join(os.path.dirname(source), "*.h"))):
    with open(path, "rb") as f:
      digest.update(f.read())
  digest = digest.hexdigest()[:16]
  root = os.path.expanduser(os.environ.get("DRS_VPT_JAX_FFI_CACHE", "~/.cache/drs_vpt_jax/ffi"))
  name = os.path.splitext(os.path.basename(source))[0]
  return os.path.join(root, f"{name}-{digest}.so")


def build(source: str) -> str:
  """The path of the compiled library of `source`, compiling it if it is not cached."""
  import jax
  cxx = compiler()
  path = library_path(source, cxx)
  if os.path.exists(path):
    return path
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fd, tmp = tempfile.mkstemp(suffix=".so", dir=os.path.dirname(path))
  os.close(fd)
  cmd = [cxx, *FLAGS, "-I", jax.ffi.include_dir(), "-I", os.path.dirname(source), source,
         "-o", tmp]
  run = subprocess.run(cmd, capture_output=True, text=True)
  if run.returncode:
    os.unlink(tmp)
    raise BuildError(f"compiling {source} failed ({' '.join(cmd)}):\n{run.stderr[-3000:]}")
  os.chmod(tmp, 0o755)  # mkstemp's 0600 would keep other users of a shared cache out
  os.replace(tmp, path)
  return path


def load(source: str) -> ctypes.CDLL:
  """The library of `source`, built if needed (BuildError when it cannot be)."""
  return ctypes.CDLL(build(source))


@functools.cache
def register_cpu_targets(source: str, targets: tuple[tuple[str, str], ...]) -> bool:
  """Build `source` and register its handlers ((XLA target name, symbol), ...) for CPU.
  False, with a warning naming the cause, where it cannot be built or $DRS_VPT_JAX_FFI=0."""
  if os.environ.get("DRS_VPT_JAX_FFI", "1") == "0":
    return False
  import jax
  try:
    library = load(source)
  except (BuildError, OSError) as e:  # no compiler, a failed build, an unusable cache
    warnings.warn(f"{os.path.basename(source)}: XLA's ops are used instead of its kernels: {e}")
    return False
  for target, symbol in targets:
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, symbol)),
                                platform="cpu")
  return True
