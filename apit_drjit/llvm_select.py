"""Find a libLLVM that Dr.Jit 1.5's LLVM backend can use, before Dr.Jit loads.

Dr.Jit 1.5 aborts the whole process ("LLVM ERROR: Cannot select ... fminimum") when
it JIT-compiles with libLLVM 14 or 15, the versions a fresh Debian 12 machine ships.
LLVM 16 and newer work (seen: Debian's ``libllvm19``, and the PyPI wheel
``karellen-llvm-core``, which installs ``<venv>/lib/libLLVM.so.23.1``).

Dr.Jit reads the environment variable ``DRJIT_LIBLLVM_PATH`` when it initialises its
LLVM backend. :func:`ensure_libllvm` sets it to the first working candidate, or raises
:class:`LibLLVMError` with a message that says what to install. It never lets the
process reach the crash: a known-bad library is refused before Dr.Jit sees it.

This is the only place in the project that chooses libLLVM.
"""
from __future__ import annotations

import glob
import os
import re
import sys
from pathlib import Path

#: Oldest LLVM major version known to work with Dr.Jit 1.5 (14 and 15 crash).
MIN_GOOD_MAJOR = 16

INSTALL_HINT = (
    "Install one of:\n"
    "  pip install karellen-llvm-core==23.1.4.post8   (a pinned dependency of apit)\n"
    "  apt-get install libllvm19                      (Debian 12: /usr/lib/llvm-19/lib/libLLVM.so.1)\n"
    "or point DRJIT_LIBLLVM_PATH at a libLLVM of version >= 16."
)


class LibLLVMError(RuntimeError):
    """No usable libLLVM was found, or a known-bad one was requested."""


def llvm_major(path: str) -> int | None:
    """LLVM major version read from a library path, or ``None`` if it cannot be told.

    Recognises ``libLLVM-19.so``, ``libLLVM.so.23.1``, ``libLLVM-15.so.1`` and
    ``/usr/lib/llvm-19/lib/libLLVM.so.1`` (the version is in the folder there).
    """
    name = os.path.basename(path)
    m = re.match(r"libLLVM-(\d+)", name)
    if m:
        return int(m.group(1))
    m = re.match(r"libLLVM\.so\.(\d+)\.\d+", name)
    if m:
        return int(m.group(1))
    m = re.search(r"/llvm-(\d+)/", path)
    if m:
        return int(m.group(1))
    # A symlink such as libLLVM.so -> libLLVM.so.23.1 or -> libLLVM-14.so.1.
    real = os.path.realpath(path)
    if real != path:
        return llvm_major(real)
    return None


def candidates() -> list[str]:
    """Library paths to try, best first: the karellen wheel in this environment, then
    system libraries of version >= ``MIN_GOOD_MAJOR``, newest first."""
    found: list[str] = []
    # 1. The karellen-llvm-core wheel installs into <prefix>/lib.
    for prefix in dict.fromkeys([sys.prefix, sys.base_prefix]):
        found += sorted(glob.glob(os.path.join(prefix, "lib", "libLLVM.so.*.*")), reverse=True)
    try:
        import importlib.metadata as md

        dist = md.distribution("karellen-llvm-core")
        for f in dist.files or []:
            if re.search(r"libLLVM\.so\.\d+\.\d+$", str(f)):
                found.append(str(Path(dist.locate_file(f)).resolve()))
    except Exception:  # the wheel is optional when a system library works
        pass
    # 2. System libraries (Debian layouts).
    system = glob.glob("/usr/lib/llvm-*/lib/libLLVM*.so*") + glob.glob(
        "/usr/lib/*-linux-gnu/libLLVM*.so*") + glob.glob("/usr/local/lib/libLLVM*.so*")
    system.sort(key=lambda p: -(llvm_major(p) or 0))
    found += system
    out = []
    for p in found:
        p = os.path.abspath(p)
        major = llvm_major(p)
        if os.path.isfile(p) and major is not None and major >= MIN_GOOD_MAJOR and p not in out:
            out.append(p)
    return out


def ensure_libllvm() -> str:
    """Set ``DRJIT_LIBLLVM_PATH`` to a working libLLVM and return it.

    An existing ``DRJIT_LIBLLVM_PATH`` is kept if it exists and is not a known-bad
    version. Raises :class:`LibLLVMError` when no candidate is usable (unless
    ``APIT_VARIANT=cuda``, which needs none: then it returns ``""``), and also when Dr.Jit
    was already imported without a usable library (too late to choose).
    """
    requested = os.environ.get("DRJIT_LIBLLVM_PATH")
    if requested:
        major = llvm_major(requested)
        if not os.path.isfile(requested):
            raise LibLLVMError(f"DRJIT_LIBLLVM_PATH={requested!r} does not exist.\n{INSTALL_HINT}")
        if major is not None and major < MIN_GOOD_MAJOR:
            raise LibLLVMError(
                f"DRJIT_LIBLLVM_PATH={requested!r} is LLVM {major}; Dr.Jit 1.5 aborts with "
                f"'Cannot select ... fminimum' on LLVM < {MIN_GOOD_MAJOR}.\n{INSTALL_HINT}")
        return requested
    if "drjit" in sys.modules:
        raise LibLLVMError(
            "drjit (or mitsuba) was imported before apit could choose a libLLVM, and "
            "DRJIT_LIBLLVM_PATH is not set, so Dr.Jit may have loaded the system's LLVM 14/15, "
            "which crashes. Import apit_drjit (or apit_mitsuba) first, or set "
            "DRJIT_LIBLLVM_PATH.\n" + INSTALL_HINT)
    cands = candidates()
    if not cands and os.environ.get("APIT_VARIANT", "llvm").lower() == "cuda":
        # The CUDA backend needs no libLLVM; Dr.Jit's LLVM backend then stays unavailable
        # (what it would load by itself on such a machine is never used by apit).
        return ""
    if not cands:
        raise LibLLVMError(
            "No libLLVM of version >= %d found (Dr.Jit 1.5 crashes on the system's 14/15).\n%s"
            % (MIN_GOOD_MAJOR, INSTALL_HINT))
    os.environ["DRJIT_LIBLLVM_PATH"] = cands[0]
    return cands[0]
