"""Make sure Dr.Jit's LLVM backend will not abort the process.

Dr.Jit 1.5 loads the first ``libLLVM*.so`` it finds. On Debian 12 that is LLVM 15, which aborts
the whole process (``LLVM ERROR: Cannot select: fmaximum``) the first time a Mitsuba camera pose
changes; LLVM 14 is refused as too old. Neither can be caught from Python, so before Dr.Jit is
imported we

1. point ``DRJIT_LIBLLVM_PATH`` at the newest libLLVM on the system (unless the user set it), and
2. run a tiny probe (render, move the camera, render again) in a *subprocess*, so that a native
   abort kills the probe and not the caller. A passing probe is cached per library file
   (path, size, mtime) and Dr.Jit version in ``~/.cache/mrpe_dr/llvm_probe.json``.

A failing probe raises :class:`LLVMUnusableError` with the fix (``apt-get install libllvm19``).
Set ``MRPE_DR_SKIP_LLVM_CHECK=1`` to skip the check (for CUDA-only machines).
"""

from __future__ import annotations

import glob
import json
import os
import re
import subprocess
import sys
from pathlib import Path

from .fsio import atomic_write_text

__all__ = ["LLVMUnusableError", "find_libllvm", "ensure_usable_llvm"]

_SEARCH_DIRS = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
    "/opt/homebrew/opt/llvm/lib",
    "/usr/local/opt/llvm/lib",
)

FIX = (
    "Install LLVM 19 and point Dr.Jit at it:\n"
    "    sudo apt-get install -y libllvm19        # Debian 12 / Ubuntu 24.04\n"
    "    export DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so\n"
    "(`./setup.sh` does the first step for you.) Dr.Jit 1.5 aborts with LLVM 15 and refuses 14."
)

_PROBE = r"""
import mitsuba as mi, drjit as dr
mi.set_variant('llvm_ad_rgb')
s = mi.load_dict({'type': 'scene', 'integrator': {'type': 'aov', 'aovs': 'dd.y:depth'},
    'sensor': {'type': 'perspective', 'fov': 40, 'film': {'type': 'hdrfilm', 'width': 8, 'height': 8}},
    's': {'type': 'sphere', 'center': [0, 0, 5]}})
dr.eval(mi.render(s))
p = mi.traverse(s)
p['sensor.to_world'] = mi.ScalarTransform4f().translate([0.1, 0, 0])
p.update()
dr.eval(mi.render(s))
print('LLVM_VERSION', '.'.join(map(str, dr.detail.llvm_version())))
"""


class LLVMUnusableError(RuntimeError):
    """Dr.Jit's LLVM backend cannot run Mitsuba on this machine."""


def _version_of(path: str) -> tuple[int, ...]:
    m = re.search(r"LLVM[-.]?(\d+)(?:\.(\d+))?(?:\.(\d+))?\.so|LLVM\.so\.(\d+)(?:\.(\d+))?", path)
    if not m:
        return (0,)
    nums = [int(g) for g in m.groups() if g is not None]
    return tuple(nums) or (0,)


def find_libllvm() -> str | None:
    """Path of the newest ``libLLVM`` shared library on the usual system paths, or None."""
    cands: list[str] = []
    for d in _SEARCH_DIRS:
        cands += glob.glob(os.path.join(d, "libLLVM-*.so")) + glob.glob(os.path.join(d, "libLLVM.so.*"))
        cands += glob.glob(os.path.join(d, "llvm-*/lib/libLLVM*.so*"))
    cands = [c for c in cands if os.path.isfile(c)]
    if not cands:
        return None
    return max(cands, key=_version_of)


def _cache_file() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mrpe_dr" / "llvm_probe.json"


def _key(lib: str | None) -> str:
    try:
        import importlib.metadata as md

        drv = md.version("drjit")
    except Exception:  # pragma: no cover - drjit missing is reported by the probe
        drv = "?"
    if lib and os.path.exists(lib):
        st = os.stat(lib)
        return f"{os.path.realpath(lib)}|{st.st_size}|{int(st.st_mtime)}|drjit-{drv}"
    return f"default|drjit-{drv}"


def ensure_usable_llvm() -> None:
    """Select a usable libLLVM for Dr.Jit or raise :class:`LLVMUnusableError` (never abort)."""
    if os.environ.get("MRPE_DR_SKIP_LLVM_CHECK") == "1":
        return
    lib = os.environ.get("DRJIT_LIBLLVM_PATH")
    if lib and not os.path.exists(lib):
        raise LLVMUnusableError(f"DRJIT_LIBLLVM_PATH={lib} does not exist.\n{FIX}")
    if not lib:
        lib = find_libllvm()
        if lib is not None:
            if _version_of(lib)[0] and _version_of(lib)[0] < 16:
                raise LLVMUnusableError(
                    f"The newest libLLVM found is {lib} (LLVM {_version_of(lib)[0]}); "
                    f"Dr.Jit needs LLVM >= 16 (tested: 19).\n{FIX}")
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
    key = _key(lib)
    cache = _cache_file()
    try:
        if json.loads(cache.read_text()).get(key) == "ok":
            return
    except (OSError, ValueError):
        pass
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                              timeout=120, env=dict(os.environ))
    except subprocess.TimeoutExpired as e:  # pragma: no cover
        raise LLVMUnusableError(f"The Dr.Jit LLVM probe hung for 120 s (libLLVM: {lib}).\n{FIX}") from e
    if proc.returncode != 0 or "LLVM_VERSION" not in proc.stdout:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[:3])
        raise LLVMUnusableError(
            f"Dr.Jit's LLVM backend failed a probe render with libLLVM {lib or '(Dr.Jit default)'} "
            f"(exit code {proc.returncode}):\n    {tail}\n{FIX}")
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        data = {}
        try:
            data = json.loads(cache.read_text())
        except (OSError, ValueError):
            pass
        data[key] = "ok"
        atomic_write_text(cache, json.dumps(data))
    except OSError:
        pass
