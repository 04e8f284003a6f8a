"""The backend choice of ``apit_drjit.variant``: the LLVM packet width asked for through
``APIT_LLVM_VECTOR_WIDTH`` is the one Dr.Jit compiles for (read back from Dr.Jit, not assumed),
kernels give the float64 brute force's answers at every width, and the CUDA check says why
it found no GPU."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from apit_drjit import variant

PROBE = r"""
import json, numpy as np
import apit_drjit
from apit_drjit import variant
from apit_ref import brute, meshes, raysets
v, f = meshes.icosphere(2)
scene = (v, f, meshes.open_scene_info(v, f, (0.1, 0.05, -0.02)))
o, d, _ = raysets.random_inside(scene, 300, 3, 16)
acc = apit_drjit.build(v, f, (0.1, 0.05, -0.02), resolution=16, method="fast")
got = np.asarray(acc.intersect(o, d).prim)
ref = brute.intersect(v, f, o, d).prim
print(json.dumps({"width": variant.packet_width(), "asked": variant.LLVM_VECTOR_WIDTH,
                  "differ": int((got != ref).sum())}))
"""


@pytest.mark.parametrize("width", [4, 8, 16])
def test_llvm_vector_width_is_set_and_reported(width):
    """A fresh process with ``APIT_LLVM_VECTOR_WIDTH=width`` compiles for ``width`` lanes
    (Dr.Jit's own report) and its hits are the brute force's (0 of 300 differ on an
    icosphere seen from inside: no edge is aimed at)."""
    env = dict(os.environ, APIT_LLVM_VECTOR_WIDTH=str(width))
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                         text=True, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r == {"width": width, "asked": width, "differ": 0}, r


def test_bad_vector_width_is_a_clear_error():
    env = dict(os.environ, APIT_LLVM_VECTOR_WIDTH="3")
    out = subprocess.run([sys.executable, "-c", "import apit_drjit"], env=env,
                         capture_output=True, text=True)
    assert out.returncode != 0 and "APIT_LLVM_VECTOR_WIDTH=3" in out.stderr


def test_packet_width_is_what_dr_jit_uses():
    """Without the variable: the width this process runs at (the CPU's: 8 on AVX2, 16 on
    AVX-512), or the one the variable set for this run."""
    w = variant.packet_width("llvm")
    assert w in (4, 8, 16)
    if variant.LLVM_VECTOR_WIDTH is not None:
        assert w == variant.LLVM_VECTOR_WIDTH


def test_cuda_status_says_why():
    ok, why = variant.cuda_status()
    assert (why == "available") == ok
    if not ok:
        assert why.startswith(("no CUDA backend", "error while initialising"))
        if why.startswith("no CUDA backend"):
            with pytest.raises(RuntimeError, match="no CUDA backend"):
                variant.set_backend("cuda")
