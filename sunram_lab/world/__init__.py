"""The simulated world, what the lab's physics does: the phantom scene (``scene``), 3D
calibration scans and their recipes (``scans``, ``calibration_lab`` for the lab-like preset,
``datasets`` for the recipe sets of ``sunram_lab/data/recipes`` and ``sunram-lab datasets``),
real-time frames (``realtime``), the robot's errors (``robot_error``), the needle in tissue
(``tissue``: bending, the lesion pushed and shifted, tracks), air and the field in the frames
(``artefacts``: bubbles, tracks, the B0-dependent artefact), the needle held in a calibration
phantom (``needle_phantom``) and the whole world as
one seeded spec of ranges (``spec``: ``World``, loadable from JSON, presets thesis, ideal,
lab, harsh).

The world knows no device: the devices' twins (``twin``) stand on it. ``from sunram_lab.world
import Scene`` imports ``scene`` alone.
"""

from __future__ import annotations

from .. import lazy_exports

#: each public name and its module (imported when the name is first used, so importing one
#: module of the package does not import the others)
_WHERE = {
    "Scene": "scene",
    "default_scene": "scene",
    "intensity_rbf": "scene",
    "ScanRecipe": "scans",
    "ScanTruth": "scans",
    "render_calibration_scan": "scans",
    "write_scan": "scans",
    "nominal_pcs_from_rbf": "scans",
    "LabPreset": "calibration_lab",
    "LAB_PRESET": "calibration_lab",
    "lab_recipe": "calibration_lab",
    "clean_recipe": "calibration_lab",
    "manual_picks": "calibration_lab",
    "load_recipes": "datasets",
    "recipe_sets": "datasets",
    "Needle": "realtime",
    "RealtimeSettings": "realtime",
    "RealtimeFrame": "realtime",
    "render_frame": "realtime",
    "tissue_entry_rbf": "realtime",
    "needle_in_phantom": "needle_phantom",
    "TISSUE_SIGNAL": "execution",
    "reached_history": "execution",
    "OpenLoopRun": "execution",
    "open_loop": "execution",
    "RobotErrorModel": "robot_error",
    "ErrorDraw": "robot_error",
    "draw_errors": "robot_error",
    "reached_q": "robot_error",
    "true_needle": "robot_error",
    "estimated_calibration": "robot_error",
    "Tissue": "tissue",
    "Air": "artefacts",
    "Bubbles": "artefacts",
    "World": "spec",
    "Drawn": "spec",
    "WorldError": "spec",
    "NotModelledError": "spec",
    "world_table": "spec",
    "preset_and_world": "spec",
}
__all__, __getattr__ = lazy_exports(__name__, _WHERE)
