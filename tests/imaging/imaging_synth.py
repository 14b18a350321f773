"""Helpers for the imaging tests: volumes with known geometry and DICOM files in tmp_path.

Every DICOM file here is generated (``write_series``/``write_enhanced``) or derived from
pydicom's own bundled MR test files; nothing is downloaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pydicom
import pydicom.uid
from scipy.spatial.transform import Rotation

from sunram_lab.imaging import Volume, pcs_from_dcs_matrix

#: An oblique orientation: rotation of the axial frame by these xyz Euler angles (deg).
OBLIQUE_EULER_DEG = (20.0, -35.0, 50.0)
ANISO_SPACING_MM = (2.5, 0.8, 1.1)


def make_volume(voxels, spacing_mm, rotation=None, origin_mm=(-40.0, 25.0, 12.5), **meta):
    """Volume whose DCS axes (n, c, r) are the columns of ``rotation`` (r = col 0, c = col 1)."""
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
    return Volume(
        np.asarray(voxels, dtype=np.float32),
        np.asarray(spacing_mm, dtype=float),
        pcs_from_dcs_matrix(rotation[:, 0], rotation[:, 1], origin_mm, spacing_mm),
        dict(meta),
    )


def oblique_rotation() -> np.ndarray:
    return Rotation.from_euler("xyz", OBLIQUE_EULER_DEG, degrees=True).as_matrix()


def edit(path: Path, change) -> None:
    """Read ``path``, call ``change(ds)``, save it back."""
    ds = pydicom.dcmread(path)
    change(ds)
    ds.save_as(path, enforce_file_format=True)


def stack_from_testfile(name: str, folder: Path, n_slices: int = 3, spacing_mm: float = 2.0):
    """A 3D series of ``n_slices`` copies of one pydicom test file, each moved along its normal.

    The pixel data are copied as stored (same transfer syntax, compressed or not).
    """
    src = pydicom.dcmread(pydicom.data.get_testdata_file(name))
    iop = np.array([float(v) for v in src.ImageOrientationPatient])
    normal = np.cross(iop[:3], iop[3:])
    ipp = np.array([float(v) for v in src.ImagePositionPatient])
    folder.mkdir(parents=True, exist_ok=True)
    series_uid = pydicom.uid.generate_uid()
    paths = []
    for k in range(n_slices):
        ds = pydicom.dcmread(pydicom.data.get_testdata_file(name))
        ds.SeriesInstanceUID = series_uid
        sop = pydicom.uid.generate_uid()
        ds.SOPInstanceUID = sop
        ds.file_meta.MediaStorageSOPInstanceUID = sop
        ds.ImagePositionPatient = [f"{x:.4f}" for x in ipp + k * spacing_mm * normal]
        path = folder / f"slice{k}"
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths
