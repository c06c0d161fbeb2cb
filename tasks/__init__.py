"""The four tasks of the paper."""
from umiable_bench.tasks.open_and_retrieve import OpenAndRetrieve
from umiable_bench.tasks.peg_in_hole import PegInHole
from umiable_bench.tasks.pick_and_place import PickAndPlace
from umiable_bench.tasks.rotate_valve import RotateValve

TASK_CLASSES = (OpenAndRetrieve, PegInHole, RotateValve, PickAndPlace)

__all__ = ["TASK_CLASSES", "OpenAndRetrieve", "PegInHole", "PickAndPlace", "RotateValve"]
