"""Path planning (thesis II-D): breast surface, targets and entry points (Algorithm 1, eq. 20),
the pose sequence of Table II, its integer steps and 10 Hz schedule.

>>> from sunram_lab import planning
>>> sorted(planning.__all__)[:3]
['DiscretePath', 'Entry', 'MANUAL_VERTICES']
"""

from .entry import (
    MANUAL_VERTICES,
    Entry,
    TargetReach,
    automatic_entry,
    check_target,
    line_entry,
    manual_entry,
    require_inside,
)
from .mesh import (
    breast_mask,
    breast_mesh_from_scan,
    contains,
    depth_along_line_mm,
    load_breast_mesh,
    ray_intersections,
    surface_nets,
    transform_mesh,
    winding_number,
)
from .path import (
    DiscretePath,
    PathSettings,
    PlannedPath,
    Schedule,
    discretise_path,
    plan_from_entry,
    plan_path,
    schedule,
)

__all__ = [
    "surface_nets",
    "breast_mask",
    "breast_mesh_from_scan",
    "load_breast_mesh",
    "transform_mesh",
    "contains",
    "winding_number",
    "ray_intersections",
    "depth_along_line_mm",
    "Entry",
    "TargetReach",
    "MANUAL_VERTICES",
    "check_target",
    "require_inside",
    "automatic_entry",
    "manual_entry",
    "line_entry",
    "PathSettings",
    "PlannedPath",
    "DiscretePath",
    "Schedule",
    "plan_path",
    "plan_from_entry",
    "discretise_path",
    "schedule",
]
