"""Trajectory planning for burr-hole procedures (thesis 2.3.5): trajectories and their numbers
(``trajectory``), clearance from critical structures and the motor strip (``safety``), presets for
Kocher's point and haematoma evacuation (``presets``), the plan file (``plan_file``), patient space
(``patient_space``) and the OpenIGTLink hand-off (``igtl``). No Qt here."""

from misen_app.core.planning.plan_file import Plan, PlanFileError, PlanMismatchError, load_plan, save_plan
from misen_app.core.planning.trajectory import Trajectory, TrajectoryError

__all__ = ["Plan", "PlanFileError", "PlanMismatchError", "Trajectory", "TrajectoryError", "load_plan",
           "save_plan"]
