"""MuJoCo's own ``mj_step`` for compiled loops: the C function of the library the bindings
loaded, called through ctypes from numba, so that a loop of physics steps with a controller
between them (the UR10e's 500 Hz servos: ten steps a tick) runs without the interpreter.

The function, the model and the data are the bindings' own (``MjModel._address``,
``MjData._address``), so a native step is the bindings' ``mujoco.mj_step(m, d)`` bit for bit
(``tests/test_ur10e.py`` holds a native episode to the Python loop's). The one difference
is MuJoCo's errors: the bindings turn an ``mju_error`` inside their calls into a Python
``mujoco.FatalError``; inside a native call there is nothing to turn it into, and MuJoCo's
default handler prints the error and ends the process. MuJoCo raises errors in ``mj_step``
only for a model it cannot step at all (an arena too small for the data); instabilities
are warnings, which both paths handle alike (the env reads MuJoCo's warning counters).
``UMIABLE_NATIVE_STEP=0`` turns the native loop off (the loop then calls the bindings).

``MJ_STEP`` is None where the library cannot be found next to the bindings.
"""
from __future__ import annotations

import ctypes
import glob
import os

import mujoco

__all__ = ["MJ_STEP", "native_step_enabled"]

_SWITCH = "UMIABLE_NATIVE_STEP"


def _load():
    here = os.path.dirname(mujoco.__file__)
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        for path in sorted(glob.glob(os.path.join(here, pattern))):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            fn = lib.mj_step
            # the pointers as 64-bit integers: numba passes integers, and the ABI passes
            # both alike (numba's ctypes support has no void* from an integer)
            fn.argtypes, fn.restype = (ctypes.c_uint64, ctypes.c_uint64), None
            return fn
    return None


MJ_STEP = _load() if ctypes.sizeof(ctypes.c_void_p) == 8 else None


def native_step_enabled() -> bool:
    """Whether compiled loops step MuJoCo natively: the library was found and
    ``$UMIABLE_NATIVE_STEP`` is not ``0``."""
    value = os.environ.get(_SWITCH, "1")
    if value not in ("0", "1"):
        raise ValueError(f"{_SWITCH}={value!r}: expected 0 or 1")
    return MJ_STEP is not None and value == "1"
