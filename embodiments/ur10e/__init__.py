"""The UR10e: the arm (``robot.py``), its velocity-limited IK controller (``ik.py``), its
500 Hz servos (``servo_kernels.py``), the IK's kernels (``ik_kernels.py``) and its tracking
cost's adjoint (``cost_kernels.py``)."""
from umiable_bench.embodiments.ur10e.robot import UR10e

__all__ = ["UR10e"]
