"""DICOM volumes and their geometry (DCS, PCS), MPR and oblique reslicing."""

from .dicom import SeriesSelectionWarning, read_series
from .mpr import (
    PLANES,
    OrthogonalViews,
    View,
    anatomical_name,
    dcs_from_pixel,
    dcs_from_pixel_matrix,
    mpr_slices,
    pcs_from_pixel,
    pixel_from_dcs,
)
from .reslice import Plane, Slice, reslice
from .volume import Volume, pcs_from_dcs_matrix

__all__ = [
    "Volume",
    "pcs_from_dcs_matrix",
    "read_series",
    "SeriesSelectionWarning",
    "PLANES",
    "View",
    "OrthogonalViews",
    "dcs_from_pixel",
    "dcs_from_pixel_matrix",
    "pixel_from_dcs",
    "pcs_from_pixel",
    "mpr_slices",
    "anatomical_name",
    "Plane",
    "Slice",
    "reslice",
]
