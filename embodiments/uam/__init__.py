"""The aerial manipulator: the robot and its disturbed variant (``robot.py``), its whole-body
MPC (``mpc.py``, the tick's and the problem's kernels in ``mpc_kernels.py``, the stage-wise
solve in ``lqr_kernels.py``), its model (``model.py``, ``model_kernels.py``) and its tracking
cost's residuals (``cost_kernels.py``)."""
from umiable_bench.embodiments.uam.robot import UAM, UAMDisturbed

__all__ = ["UAM", "UAMDisturbed"]
