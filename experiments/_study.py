"""What every study script shares: the machine's description and a resumable record file.

:class:`Records` is a JSON list of result records (one dict per measured cell) that is
rewritten atomically after every cell, so an interrupted sweep resumes where it stopped:
a script asks :meth:`Records.done` for each cell's key before measuring it.
"""
from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

REPORTS = Path(__file__).resolve().parents[1] / "reports"


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine(variant: str) -> dict:
    """The machine and software a figure was measured with (for every report header)."""
    import drjit as dr
    import mitsuba as mi

    from apit_drjit.variant import packet_width

    info = {"cpu": cpu_model(), "threads": os.cpu_count(),
            "os": f"{platform.system()} {platform.release()}",
            "variant": variant, "drjit": dr.__version__, "mitsuba": mi.__version__,
            # the SIMD width the kernels ran at, as Dr.Jit reports it (not assumed)
            "packet_width": packet_width("cuda" if variant.startswith("cuda") else "llvm"),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    if variant.startswith("cuda"):
        try:
            import subprocess
            gpu = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version",
                                  "--format=csv,noheader"], capture_output=True, text=True,
                                 timeout=20).stdout.strip()
            info["gpu"] = gpu or "unknown GPU"
        except Exception as e:   # the report still says that it was a CUDA run
            info["gpu"] = f"unknown GPU ({e})"
    return info


def machine_line(m: dict) -> str:
    gpu = f"; GPU {m['gpu']}" if m.get("gpu") else ""
    width = f", {m['packet_width']}-lane packets" if m.get("packet_width") else ""
    return (f"{m['cpu']}, {m['threads']} threads, {m['os']}{gpu}; Mitsuba {m['mitsuba']} "
            f"variant `{m['variant']}`, Dr.Jit {m['drjit']}{width}; measured {m['date']}")


def study_backends() -> tuple:
    """Every backend of the registry (``apit_mitsuba.intersection.backends.BACKENDS``) that a
    study renders with, in its order: all but ``bruteforce`` (every ray against every
    triangle, the tests' structure-free backend; far too slow for study scenes). A backend
    added to the registry appears in every study that uses this."""
    from apit_mitsuba.intersection import backends

    return tuple(b for b in backends.BACKENDS if b != "bruteforce")


def kernel_timed(fn):
    """``(fn(), wall ms, kernel ms)`` of one call: the wall time of ``fn`` (which should
    evaluate and synchronise what it times) and the execution time of the JIT kernels it
    launched, from Dr.Jit's kernel history (on during the call, as it was after)."""
    import drjit as dr

    was = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        t0 = time.perf_counter()
        out = fn()
        wall = (time.perf_counter() - t0) * 1e3
        kernel = sum(h.get("execution_time", 0.0) for h in dr.kernel_history()
                     if h.get("type") == dr.KernelType.JIT)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, was)
    return out, wall, kernel


def measure_scenes(rec: "Records", names, measure, write, **key) -> None:
    """The per-scene loop of a resumable study: for each scene name not yet in ``rec``
    (its other key fields in ``key``), ``rec.add(measure(name))`` and ``write()``; a scene
    whose data is missing (``SceneDataError``: its mesh) is skipped with the error's
    message; ``write()`` once more at the end."""
    from apit_mitsuba.scenes import SceneDataError

    for name in names:
        if rec.done(scene=name, **key):
            print(f"{name}: measured already (--fresh to redo)")
            continue
        try:
            rec.add(measure(name))
        except SceneDataError as e:
            print(f"skipping {name}: {e}")
            continue
        write()
    write()


class Records:
    """A JSON list of result dicts in ``path``, saved after every :meth:`add`.

    ``key_fields`` name the fields that identify a cell (e.g. scene, backend, resolution);
    ``fresh=True`` starts over (the old file is replaced at the first save).
    """

    def __init__(self, path: Path, key_fields: tuple, fresh: bool = False):
        self.path = Path(path)
        self.key_fields = tuple(key_fields)
        self.items: list = []
        if self.path.is_file() and not fresh:
            self.items = json.loads(self.path.read_text())

    def key(self, rec: dict) -> tuple:
        return tuple(rec.get(k) for k in self.key_fields)

    def done(self, **key) -> dict | None:
        k = tuple(key.get(f) for f in self.key_fields)
        for rec in self.items:
            if self.key(rec) == k:
                return rec
        return None

    def add(self, rec: dict) -> None:
        k = self.key(rec)
        self.items = [r for r in self.items if self.key(r) != k] + [rec]
        self.save()

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.items, indent=1) + "\n")
        os.replace(tmp, self.path)
