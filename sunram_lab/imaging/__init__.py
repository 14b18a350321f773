"""DICOM volumes and their geometry (DCS, PCS), MPR and oblique reslicing."""

from .volume import Volume, pcs_from_dcs_matrix

__all__ = ["Volume", "pcs_from_dcs_matrix"]
