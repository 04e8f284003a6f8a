"""apit_drjit: the A-Buffer / A-PIT ray-intersection structure as Dr.Jit kernels.

Importing this package first chooses a working libLLVM (see :mod:`.llvm_select`),
then Dr.Jit. It knows nothing of Mitsuba scenes or integrators.
"""
from .variant import backend, set_backend, types, mitsuba_variant, cuda_available  # noqa: F401
from .accel import Accel, BudgetError, Hits, build, METHODS  # noqa: F401,E402
