"""The robot model shared by every subsystem: parameters, kinematics, dynamics, geometry.

Pure numpy/shapely, no I/O (docs/architecture.md §5).
"""

from testbed.model.dynamics import DualArmModel
from testbed.model.frames import body_to_table, rot, table_to_body, unit, wrap
from testbed.model.params import RobotParams

__all__ = ["DualArmModel", "RobotParams", "body_to_table", "rot", "table_to_body", "unit", "wrap"]
