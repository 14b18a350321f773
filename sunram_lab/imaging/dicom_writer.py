"""Writing simulated scans as DICOM MR series (classic single-frame and Enhanced MR multi-frame).

The twin's scanner writes its calibration scans through these, with the invented Siemens
MAGNETOM Aera provenance the simulator gives them; the reader (``sunram_lab.imaging.dicom``)
knows nothing of them. Both writers are byte-reproducible: UIDs derive from the series
description and the volume's content, never from a clock or a random source.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pydicom
import pydicom.uid
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.valuerep import format_number_as_ds

from ..errors import DicomError
from .dicom import IOP_TOLERANCE
from .volume import Volume, orthonormal_directions

__all__ = ["write_series", "write_enhanced", "content_uid"]


def content_uid(volume: Volume, *labels: str) -> str:
    """A UID derived from the volume's voxels and geometry and ``labels`` (no clock, no RNG),
    so writing the same volume twice gives byte-identical files."""
    import hashlib

    digest = hashlib.sha256(np.ascontiguousarray(volume.voxels).tobytes())
    digest.update(np.asarray(volume.pcs_from_dcs, dtype=float).tobytes())
    digest.update(np.asarray(volume.spacing_mm, dtype=float).tobytes())
    return pydicom.uid.generate_uid(entropy_srcs=[digest.hexdigest(), *labels])


def _ds(x) -> str:
    return format_number_as_ds(float(x))


def _canonical(volume: Volume) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(voxels, row_dir, col_dir, p0) with slices ascending along n = r × c (DICOM's order).

    ``volume.pcs_from_dcs`` must have orthonormal columns (n', c, r) with n' = ±(r × c), within
    the tolerance :func:`read_series` accepts for ImageOrientationPatient (``IOP_TOLERANCE``):
    r and c are re-orthonormalised (c against r) before writing, so what the reader accepts the
    writer writes. A volume whose k axis runs against r × c is written flipped, which keeps
    every voxel's PCS position.
    """
    lin = volume.pcs_from_dcs[:3, :3]
    if not np.allclose(lin.T @ lin, np.eye(3), atol=2 * IOP_TOLERANCE, rtol=0):
        raise DicomError(
            "write: pcs_from_dcs[:3, :3] must have orthonormal columns (DCS is in mm; within "
            f"{2 * IOP_TOLERANCE:g}); got {lin.round(6).tolist()} — DICOM cannot store sheared "
            "or scaled geometry"
        )
    n_dcs = lin[:, 0]
    r, c = orthonormal_directions(lin[:, 2], lin[:, 1])
    vox = np.asarray(volume.voxels)
    p0 = volume.pcs_from_dcs[:3, 3].copy()
    if n_dcs @ np.cross(r, c) < 0:
        p0 = p0 + n_dcs * volume.spacing_mm[0] * (vox.shape[0] - 1)
        vox = vox[::-1]
    return vox, r, c, p0


def _quantise(voxels: np.ndarray, bits_stored: int) -> tuple[np.ndarray, float, float]:
    """Stored uint16 values, slope and intercept with ``voxels ≈ stored·slope + intercept``."""
    v = np.asarray(voxels, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise DicomError("write: voxels contain NaN or inf; DICOM cannot store them")
    top = (1 << bits_stored) - 1
    lo, hi = float(v.min()), float(v.max())
    if np.all(v == np.round(v)) and lo >= 0 and hi <= top:
        return v.astype(np.uint16), 1.0, 0.0
    intercept = float(_ds(lo))
    slope = float(_ds((hi - intercept) / top)) if hi > intercept else 1.0
    while np.round((hi - intercept) / slope) > top:  # DS rounding made the slope too small
        slope = float(_ds(slope * (1 + 1e-12) + 1e-15))
    stored = np.clip(np.round((v - intercept) / slope), 0, top).astype(np.uint16)
    return stored, slope, intercept


def _common(
    ds: Dataset,
    *,
    series_description: str,
    manufacturer_model: str,
    patient_name: str,
    patient_id: str,
    patient_position: str,
    series_number: int,
    series_uid: str,
    study_uid: str,
    frame_of_reference_uid: str,
    rows: int,
    columns: int,
    bits_stored: int,
) -> None:
    """Patient, study, series, equipment and image-pixel attributes (Siemens-like)."""
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.PatientName = patient_name
    ds.PatientID = patient_id
    ds.PatientBirthDate = ""
    ds.PatientSex = "O"
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.FrameOfReferenceUID = frame_of_reference_uid
    ds.PositionReferenceIndicator = ""
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = "20240101"
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = "120000.000000"
    ds.StudyID = "1"
    ds.AccessionNumber = ""
    ds.ReferringPhysicianName = ""
    ds.Modality = "MR"
    ds.SeriesNumber = series_number
    ds.SeriesDescription = series_description
    ds.ProtocolName = series_description
    ds.BodyPartExamined = "BREAST"
    ds.PatientPosition = patient_position
    ds.Manufacturer = "SIEMENS"
    ds.ManufacturerModelName = manufacturer_model
    ds.InstitutionName = "University of Twente"
    ds.StationName = "SUNRAMTWIN"
    ds.SoftwareVersions = "syngo MR E11"
    ds.MagneticFieldStrength = "1.5"
    ds.ImagingFrequency = "63.676"
    ds.ImagedNucleus = "1H"
    ds.ScanningSequence = "GR"
    ds.SequenceVariant = ["SP", "OSP"]
    ds.ScanOptions = ""
    ds.MRAcquisitionType = "3D"
    ds.RepetitionTime = "5.0"
    ds.EchoTime = "2.0"
    ds.FlipAngle = "10"
    ds.EchoTrainLength = 1
    ds.ReceiveCoilName = "BreastCoil"
    ds.TransmitCoilName = "Body"
    ds.InPlanePhaseEncodingDirection = "ROW"
    ds.AcquisitionMatrix = [0, columns, rows, 0]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows = rows
    ds.Columns = columns
    ds.BitsAllocated = 16
    ds.BitsStored = bits_stored
    ds.HighBit = bits_stored - 1
    ds.PixelRepresentation = 0


def _file_meta(sop_class: str, sop_instance: str) -> FileMetaDataset:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_instance
    meta.TransferSyntaxUID = pydicom.uid.ExplicitVRLittleEndian
    meta.ImplementationClassUID = pydicom.uid.PYDICOM_IMPLEMENTATION_UID
    return meta


def _check_volume(volume, bits_stored: int) -> None:
    if not isinstance(volume, Volume):
        raise DicomError(f"write: expected a Volume, got {type(volume).__name__}")
    if not 8 <= bits_stored <= 16:
        raise DicomError(f"write: bits_stored expected 8..16, got {bits_stored}")


def write_series(
    volume: Volume,
    folder: str | os.PathLike,
    *,
    series_description: str = "sunram_lab t1_fl3d_tra",
    manufacturer_model: str = "MAGNETOM Aera",
    patient_name: str = "Phantom^Sunram",
    patient_id: str = "SUNRAM-PHANTOM",
    patient_position: str = "HFP",
    series_number: int = 1,
    series_uid: str | None = None,
    study_uid: str | None = None,
    frame_of_reference_uid: str | None = None,
    bits_stored: int = 16,
    filename_pattern: str = "IM_{index:04d}.dcm",
) -> list[Path]:
    """Write ``volume`` as an MR Image Storage series, one file per slice.

    Per slice k: ImagePositionPatient = ``pcs_from_dcs @ (k·Δk, 0, 0)`` (eq. 23),
    ImageOrientationPatient = (r, c) from its columns, PixelSpacing = (Δr, Δc), SliceThickness =
    SpacingBetweenSlices = Δk, SliceLocation = position along n, InstanceNumber = k + 1. Float
    data (or integers outside 0..2**bits_stored − 1) are stored as uint16 with one
    RescaleSlope/RescaleIntercept for the series; the round trip error is at most slope / 2.
    Equipment tags are Siemens-like (Manufacturer SIEMENS, 1.5 T, ``manufacturer_model``), and
    the patient position defaults to HFP (prone, as in breast MRI).

    Parameters
    ----------
    volume : Volume
        Voxels (K, I, J); ``pcs_from_dcs`` with orthonormal columns (mm).
    folder : path
        Created if missing; existing files of the same name are overwritten.
    series_uid, study_uid, frame_of_reference_uid : str, optional
        UIDs; the series UID derives from the volume's content when omitted, and SOP instance
        UIDs (and omitted study/frame-of-reference UIDs) from the series UID, so the same
        volume gives identical files.
    bits_stored : int
        8..16; values use 0..2**bits_stored − 1 of the uint16 words.
    filename_pattern : str
        ``str.format`` pattern with ``index`` (0-based slice index).

    Returns
    -------
    list of Path
        The files written, in slice order (ascending along n).

    Raises
    ------
    DicomError
        A non-orthonormal ``pcs_from_dcs`` or NaN/inf voxels.
    """
    _check_volume(volume, bits_stored)
    vox, r, c, p0 = _canonical(volume)
    stored, slope, intercept = _quantise(vox, bits_stored)
    n = np.cross(r, c)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or content_uid(volume, series_description, "series")
    study_uid = study_uid or pydicom.uid.generate_uid(entropy_srcs=[series_uid, "study"])
    frame_of_reference_uid = frame_of_reference_uid or pydicom.uid.generate_uid(
        entropy_srcs=[series_uid, "frame of reference"]
    )
    dk, dr, dc = volume.spacing_mm
    out = []
    for k in range(vox.shape[0]):
        # deterministic from the series UID, so a rebuild with the same UIDs is byte-identical
        sop = pydicom.uid.generate_uid(entropy_srcs=[series_uid, "slice", str(k)])
        ds = Dataset()
        ds.file_meta = _file_meta(pydicom.uid.MRImageStorage, sop)
        ds.SOPClassUID = pydicom.uid.MRImageStorage
        ds.SOPInstanceUID = sop
        ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "ND"]
        _common(
            ds,
            series_description=series_description,
            manufacturer_model=manufacturer_model,
            patient_name=patient_name,
            patient_id=patient_id,
            patient_position=patient_position,
            series_number=series_number,
            series_uid=series_uid,
            study_uid=study_uid,
            frame_of_reference_uid=frame_of_reference_uid,
            rows=vox.shape[1],
            columns=vox.shape[2],
            bits_stored=bits_stored,
        )
        position = p0 + n * (k * dk)
        ds.InstanceNumber = k + 1
        ds.AcquisitionNumber = 1
        ds.ImagePositionPatient = [_ds(x) for x in position]
        ds.ImageOrientationPatient = [_ds(x) for x in np.r_[r, c]]
        ds.SliceLocation = _ds(position @ n)
        ds.PixelSpacing = [_ds(dr), _ds(dc)]
        ds.SliceThickness = _ds(dk)
        ds.SpacingBetweenSlices = _ds(dk)
        ds.RescaleSlope = _ds(slope)
        ds.RescaleIntercept = _ds(intercept)
        ds.RescaleType = "US"
        ds.WindowCenter = _ds(intercept + slope * float(stored.mean()))
        ds.WindowWidth = _ds(max(slope * float(np.ptp(stored)), 1.0))
        ds.PixelData = np.ascontiguousarray(stored[k]).tobytes()
        path = folder / filename_pattern.format(index=k)
        ds.save_as(path, enforce_file_format=True)
        out.append(path)
    return out


def write_enhanced(
    volume: Volume,
    path: str | os.PathLike,
    *,
    series_description: str = "sunram_lab enhanced",
    manufacturer_model: str = "MAGNETOM Aera",
    series_uid: str | None = None,
    frame_order: Sequence[int] | None = None,
    per_frame_geometry: bool = False,
    bits_stored: int = 16,
) -> Path:
    """Write ``volume`` as one Enhanced MR Image Storage file (multi-frame).

    Geometry lives in the functional groups: PlanePositionSequence per frame;
    PlaneOrientationSequence, PixelMeasuresSequence and PixelValueTransformationSequence in
    SharedFunctionalGroupsSequence (or per frame with ``per_frame_geometry=True``). The file
    carries what :func:`read_series` and common viewers need; it is not a complete IOD (no
    MR image/contrast functional groups beyond those named here).

    Parameters
    ----------
    volume : Volume
    path : file path (parent folders are created)
    frame_order : sequence of int, optional
        Slice index stored in each frame (a permutation of range(K)); lets tests store frames
        out of spatial order. Default: ascending.
    per_frame_geometry : bool
        Put orientation, pixel measures and rescale in every per-frame item instead of shared.

    Returns
    -------
    Path of the file written.
    """
    _check_volume(volume, bits_stored)
    vox, r, c, p0 = _canonical(volume)
    stored, slope, intercept = _quantise(vox, bits_stored)
    K = vox.shape[0]
    order = list(range(K)) if frame_order is None else [int(i) for i in frame_order]
    if sorted(order) != list(range(K)):
        raise DicomError(f"write_enhanced: frame_order must permute range({K}), got {order}")
    n = np.cross(r, c)
    dk, dr, dc = volume.spacing_mm
    series_uid = series_uid or content_uid(volume, series_description, "enhanced series")
    sop = pydicom.uid.generate_uid(entropy_srcs=[series_uid, "instance"])
    ds = Dataset()
    ds.file_meta = _file_meta(pydicom.uid.EnhancedMRImageStorage, sop)
    ds.SOPClassUID = pydicom.uid.EnhancedMRImageStorage
    ds.SOPInstanceUID = sop
    ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "NONE"]
    _common(
        ds,
        series_description=series_description,
        manufacturer_model=manufacturer_model,
        patient_name="Phantom^Sunram",
        patient_id="SUNRAM-PHANTOM",
        patient_position="HFP",
        series_number=1,
        series_uid=series_uid,
        study_uid=pydicom.uid.generate_uid(entropy_srcs=[series_uid, "study"]),
        frame_of_reference_uid=pydicom.uid.generate_uid(
            entropy_srcs=[series_uid, "frame of reference"]
        ),
        rows=vox.shape[1],
        columns=vox.shape[2],
        bits_stored=bits_stored,
    )
    ds.InstanceNumber = 1
    ds.NumberOfFrames = K
    ds.ContentQualification = "RESEARCH"

    def orientation():
        item = Dataset()
        item.ImageOrientationPatient = [_ds(x) for x in np.r_[r, c]]
        return DicomSequence([item])

    def measures():
        item = Dataset()
        item.PixelSpacing = [_ds(dr), _ds(dc)]
        item.SliceThickness = _ds(dk)
        item.SpacingBetweenSlices = _ds(dk)
        return DicomSequence([item])

    def value_transform():
        item = Dataset()
        item.RescaleSlope = _ds(slope)
        item.RescaleIntercept = _ds(intercept)
        item.RescaleType = "US"
        return DicomSequence([item])

    shared = Dataset()
    if not per_frame_geometry:
        shared.PlaneOrientationSequence = orientation()
        shared.PixelMeasuresSequence = measures()
        shared.PixelValueTransformationSequence = value_transform()
    per_frame = []
    for f, k in enumerate(order):
        item = Dataset()
        pos = Dataset()
        pos.ImagePositionPatient = [_ds(x) for x in p0 + n * (k * dk)]
        item.PlanePositionSequence = DicomSequence([pos])
        content = Dataset()
        content.InStackPositionNumber = k + 1
        content.StackID = "1"
        content.FrameAcquisitionNumber = f + 1
        item.FrameContentSequence = DicomSequence([content])
        if per_frame_geometry:
            item.PlaneOrientationSequence = orientation()
            item.PixelMeasuresSequence = measures()
            item.PixelValueTransformationSequence = value_transform()
        per_frame.append(item)
    ds.SharedFunctionalGroupsSequence = DicomSequence([shared])
    ds.PerFrameFunctionalGroupsSequence = DicomSequence(per_frame)
    ds.PixelData = np.ascontiguousarray(stored[order]).tobytes()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(path, enforce_file_format=True)
    return path
