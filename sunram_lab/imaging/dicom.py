"""Read and write MR DICOM series as a :class:`~sunram_lab.imaging.volume.Volume`.

Geometry (thesis II-F, eq. 23; DICOM PS3.3 C.7.6.2): ImageOrientationPatient (0020,0037) gives
the row direction r (along a row, increasing column) and the column direction c (down a column,
increasing row) in PCS (LPS); the slice normal is n = r × c. Slices are sorted by their
ImagePositionPatient (0020,0032) projected on n, ascending, and the slice spacing Δk is the
distance between neighbouring projections. Slice order never comes from InstanceNumber or
SliceLocation, spacing never from SliceThickness or SpacingBetweenSlices, and nothing falls back
to a default of 1 mm: a series whose geometry cannot be trusted raises
:class:`~sunram_lab.errors.DicomError` naming the file and the tag.

Single-slice series are rejected (``DicomError``): their slice spacing cannot be derived from
positions, and a 2D image is not a calibration volume. Read a 2D image with pydicom directly.

Files without the 128-byte preamble and ``DICM`` prefix (old exporters write them) are read
with ``force=True`` when DICOM elements parse from them; stray files that are not DICOM (a text
file named ``.dcm``, an empty file) are skipped and listed in ``metadata["skipped_files"]``,
with the reason in ``metadata["skipped_reasons"]``. A file with the prefix that does not parse
is an error.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
import pydicom.misc
import pydicom.uid
from pydicom.dataset import Dataset

from ..errors import DicomError
from .volume import Volume, orthonormal_directions, pcs_from_dcs_matrix

__all__ = ["SeriesSelectionWarning", "read_series", "IOP_TOLERANCE"]

#: Slice spacing may vary by at most this much (3D Slicer's threshold), mm.
SPACING_TOLERANCE_MM = 0.01
#: Direction cosines of two slices agree when every component differs by less than this.
ORIENTATION_TOLERANCE = 1e-4
#: ImageOrientationPatient is accepted when |r|, |c| are within this of 1 and |r·c| below it
#: (scanners round the cosines, e.g. to 5 or 6 decimals); r and c are then re-orthonormalised
#: (c against r, Gram-Schmidt). write_series accepts geometry within the same tolerance.
IOP_TOLERANCE = 1e-3

_TAGS = {
    "ImagePositionPatient": "(0020,0032)",
    "ImageOrientationPatient": "(0020,0037)",
    "PixelSpacing": "(0028,0030)",
    "Rows": "(0028,0010)",
    "Columns": "(0028,0011)",
    "SeriesInstanceUID": "(0020,000E)",
    "PixelData": "(7FE0,0010)",
    "RescaleSlope": "(0028,1053)",
    "RescaleIntercept": "(0028,1052)",
    "BitsAllocated": "(0028,0100)",
    "BitsStored": "(0028,0101)",
    "PixelRepresentation": "(0028,0103)",
    "SamplesPerPixel": "(0028,0002)",
}

_INSTALL_HINT = (
    "install a decoder plugin (`pip install pylibjpeg pylibjpeg-libjpeg pylibjpeg-openjpeg` "
    "or `pip install python-gdcm`; JPEG-LS also `pip install pyjpegls`), or decompress the "
    "series first (e.g. `gdcmconv --raw in.dcm out.dcm` or dcmtk `dcmdjpeg`/`dcmdjpls`)"
)


#: SOP classes read as MR images: MR, Enhanced MR, Legacy Converted Enhanced MR.
_MR_IMAGE_CLASSES = frozenset(
    {
        str(pydicom.uid.MRImageStorage),
        str(pydicom.uid.EnhancedMRImageStorage),
        "1.2.840.10008.5.1.4.1.1.4.4",
    }
)


class SeriesSelectionWarning(UserWarning):
    """A folder held several series; the message names the one loaded and the others."""


def _tag(name: str) -> str:
    return f"{name} {_TAGS.get(name, '')}".rstrip()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Frame:
    """One 2D image of a series: a classic file or one frame of a multi-frame file."""

    path: Path
    frame: int | None  # None: single-frame file; else index into the multi-frame file
    row_dir: np.ndarray  # unit
    col_dir: np.ndarray  # unit, Gram-Schmidt'ed against row_dir
    iop_raw: np.ndarray  # (6,) ImageOrientationPatient as stored
    position_mm: np.ndarray
    pixel_spacing_mm: np.ndarray  # (Δr, Δc)
    rows: int
    columns: int
    slope: float
    intercept: float

    @property
    def where(self) -> str:
        return self.path.name if self.frame is None else f"{self.path.name} frame {self.frame + 1}"


def _list_files(path, recursive: bool) -> list[Path]:
    if isinstance(path, str | os.PathLike):
        p = Path(path)
        if p.is_dir():
            pattern = "**/*" if recursive else "*"
            return sorted(f for f in p.glob(pattern) if f.is_file())
        if p.is_file():
            return [p]
        raise DicomError(
            f"{p}: no such file or folder; give a folder of DICOM files or DICOM files"
        )
    files = [Path(f) for f in path]
    for f in files:
        if not f.is_file():
            raise DicomError(f"{f}: no such file; give the paths of existing DICOM files")
    return files


def _read_header_without_preamble(path: Path) -> tuple[Dataset | None, str]:
    """(dataset, "") of a DICOM file without the preamble, or (None, why it is not DICOM)."""
    if path.stat().st_size == 0:
        return None, "empty file"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = pydicom.dcmread(path, stop_before_pixels=True, force=True)
            identified = any(
                str(ds.get(name, "") or "").strip()
                for name in ("SOPClassUID", "SeriesInstanceUID", "SOPInstanceUID")
            )
    except Exception as exc:  # noqa: BLE001 - any parse failure means "not DICOM" here
        return None, f"not DICOM: no DICM prefix and no DICOM elements ({type(exc).__name__})"
    if not identified:
        return None, "not DICOM: no DICM prefix and no SOP class or series UID"
    return ds, ""


def _read_header(path: Path) -> Dataset:
    try:
        return pydicom.dcmread(path, stop_before_pixels=True)
    except Exception as exc:  # pydicom raises many types for a cut or corrupt file
        raise DicomError(
            f"{path.name}: has the DICM prefix but its header cannot be read "
            f"({type(exc).__name__}: {exc}); the file is probably truncated or corrupt — "
            "copy it again from the scanner/PACS or remove it from the folder"
        ) from exc


def _n_frames(ds: Dataset) -> int:
    try:
        return int(ds.get("NumberOfFrames", 1) or 1)
    except (TypeError, ValueError):
        return 1


def _functional(ds: Dataset, frame: int, seq: str, attr: str):
    """Value of ``seq > attr`` for one frame: per-frame group first, then the shared group."""
    for groups_name, index in (
        ("PerFrameFunctionalGroupsSequence", frame),
        ("SharedFunctionalGroupsSequence", 0),
    ):
        groups = ds.get(groups_name)
        if groups is None or len(groups) <= index:
            continue
        item = groups[index].get(seq)
        if item is not None and len(item) > 0 and attr in item[0]:
            return item[0].get(attr)
    return None


def _fmt(values) -> str:
    """Numbers for a message: ``[2.0, 0.0, 0.5]`` (plain floats, not ``np.float64(2.0)``)."""
    return str([float(f"{float(v):.6g}") for v in np.ravel(values)])


def _float_vector(value, n: int, where: str, name: str) -> np.ndarray:
    try:
        arr = np.asarray([float(v) for v in value], dtype=float)
    except (TypeError, ValueError) as exc:
        raise DicomError(f"{where}: {_tag(name)} is not numeric (got {value!r})") from exc
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise DicomError(f"{where}: {_tag(name)} expected {n} finite numbers, got {value!r}")
    return arr


def _frames_of(path: Path, ds: Dataset) -> list[_Frame]:
    """Geometry and rescale of every 2D image in one file (classic or Enhanced multi-frame)."""
    for name in ("Rows", "Columns"):
        if name not in ds:
            raise DicomError(f"{path.name}: missing {_tag(name)}; cannot size the image")
    rows, columns = int(ds.Rows), int(ds.Columns)
    out = []
    multi = "PerFrameFunctionalGroupsSequence" in ds or "SharedFunctionalGroupsSequence" in ds
    for f in range(_n_frames(ds)):
        if multi:
            where = f"{path.name} frame {f + 1}"
            src = {
                "ImagePositionPatient": _functional(
                    ds, f, "PlanePositionSequence", "ImagePositionPatient"
                ),
                "ImageOrientationPatient": _functional(
                    ds, f, "PlaneOrientationSequence", "ImageOrientationPatient"
                ),
                "PixelSpacing": _functional(ds, f, "PixelMeasuresSequence", "PixelSpacing"),
                "RescaleSlope": _functional(
                    ds, f, "PixelValueTransformationSequence", "RescaleSlope"
                ),
                "RescaleIntercept": _functional(
                    ds, f, "PixelValueTransformationSequence", "RescaleIntercept"
                ),
            }
            # some writers keep top-level attributes too; use them only as a last resort
            for k in src:
                if src[k] is None and k in ds:
                    src[k] = ds.get(k)
            ctx = "in PerFrameFunctionalGroupsSequence or SharedFunctionalGroupsSequence"
        else:
            where = path.name
            src = {k: ds.get(k) for k in _TAGS if k in ds}
            ctx = ""
        for name in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing"):
            if src.get(name) is None:
                raise DicomError(
                    f"{where}: missing {_tag(name)} {ctx}".rstrip()
                    + "; the slice cannot be placed in the patient frame. Re-export the series "
                    "with its geometry (an anonymiser may have stripped it); no default is assumed"
                )
        iop = _float_vector(src["ImageOrientationPatient"], 6, where, "ImageOrientationPatient")
        r, c = iop[:3], iop[3:]
        if (
            abs(np.linalg.norm(r) - 1) > IOP_TOLERANCE
            or abs(np.linalg.norm(c) - 1) > IOP_TOLERANCE
            or abs(r @ c) > IOP_TOLERANCE
        ):
            raise DicomError(
                f"{where}: {_tag('ImageOrientationPatient')} expected two orthonormal direction "
                f"cosines (within {IOP_TOLERANCE:g}), got {_fmt(iop)} "
                f"(|r| = {np.linalg.norm(r):.6g}, |c| = {np.linalg.norm(c):.6g}, "
                f"r·c = {r @ c:.3g})"
            )
        r_unit, c_unit = orthonormal_directions(r, c)
        spacing = _float_vector(src["PixelSpacing"], 2, where, "PixelSpacing")
        if np.any(spacing <= 0):
            raise DicomError(
                f"{where}: {_tag('PixelSpacing')} expected > 0 mm, got {_fmt(spacing)}"
            )
        slope = src.get("RescaleSlope")
        intercept = src.get("RescaleIntercept")
        out.append(
            _Frame(
                path=path,
                frame=f if multi or _n_frames(ds) > 1 else None,
                row_dir=r_unit,
                col_dir=c_unit,
                iop_raw=iop,
                position_mm=_float_vector(
                    src["ImagePositionPatient"], 3, where, "ImagePositionPatient"
                ),
                pixel_spacing_mm=spacing,
                rows=rows,
                columns=columns,
                slope=1.0 if slope is None else float(slope),
                intercept=0.0 if intercept is None else float(intercept),
            )
        )
    return out


def _check_and_sort(frames: list[_Frame]) -> tuple[list[_Frame], float]:
    """Check one orientation/matrix/spacing, sort along n and return (sorted frames, Δk mm)."""
    first = frames[0]
    for fr in frames[1:]:
        if not (
            np.allclose(fr.row_dir, first.row_dir, atol=ORIENTATION_TOLERANCE, rtol=0)
            and np.allclose(fr.col_dir, first.col_dir, atol=ORIENTATION_TOLERANCE, rtol=0)
        ):
            raise DicomError(
                f"mixed orientations: {fr.where} has {_tag('ImageOrientationPatient')} "
                f"{np.round(np.r_[fr.row_dir, fr.col_dir], 6).tolist()} but {first.where} has "
                f"{np.round(np.r_[first.row_dir, first.col_dir], 6).tolist()}; a volume needs one "
                "orientation — this looks like a localiser or a multi-stack series; load one "
                "stack: give only its files (or a folder holding only them)"
            )
        if (fr.rows, fr.columns) != (first.rows, first.columns):
            raise DicomError(
                f"{fr.where}: {_tag('Rows')}/{_tag('Columns')} = {fr.rows}x{fr.columns}, but "
                f"{first.where} is {first.rows}x{first.columns}; a volume needs one matrix size"
            )
        if not np.allclose(fr.pixel_spacing_mm, first.pixel_spacing_mm, atol=1e-4, rtol=0):
            raise DicomError(
                f"{fr.where}: {_tag('PixelSpacing')} = {fr.pixel_spacing_mm.tolist()} mm, but "
                f"{first.where} has {first.pixel_spacing_mm.tolist()} mm; a volume needs one "
                "pixel spacing"
            )
    if len(frames) < 2:
        raise DicomError(
            f"{first.where}: the series has a single slice; its slice spacing cannot be derived "
            f"from {_tag('ImagePositionPatient')} (SliceThickness is never used), so it is not a "
            "3D volume. Give the folder or the files of a 3D series (many slices along one "
            "normal)"
        )
    n = np.cross(first.row_dir, first.col_dir)
    n /= np.linalg.norm(n)
    proj = np.array([fr.position_mm @ n for fr in frames])
    order = np.argsort(proj, kind="stable")
    frames = [frames[o] for o in order]
    proj = proj[order]
    p0 = frames[0].position_mm
    for fr, s in zip(frames, proj, strict=True):
        off = fr.position_mm - p0 - (s - proj[0]) * n
        if np.linalg.norm(off) > SPACING_TOLERANCE_MM:
            raise DicomError(
                f"{fr.where}: {_tag('ImagePositionPatient')} is {np.linalg.norm(off):.3f} mm off "
                f"the line through {frames[0].where} along the slice normal {n.round(6).tolist()} "
                "(a gantry tilt or sheared stack); only stacks along the normal are supported"
            )
    gaps = np.diff(proj)
    for a in range(len(gaps)):
        if gaps[a] < SPACING_TOLERANCE_MM:
            raise DicomError(
                f"{frames[a].where} and {frames[a + 1].where} have the same "
                f"{_tag('ImagePositionPatient')} along the normal ({proj[a]:.4f} mm): the series "
                "holds several images per position (multi-echo, dynamic or duplicate files); "
                "give only the files of one echo/time point (or a folder holding only them)"
            )
    spacing = float(np.median(gaps))
    if np.any(np.abs(gaps - spacing) > SPACING_TOLERANCE_MM):
        raise DicomError(_spacing_message(frames, proj, gaps))
    return frames, spacing


def _spacing_message(frames: list[_Frame], proj: np.ndarray, gaps: np.ndarray) -> str:
    """Why the gaps between sorted slices are not equal: missing slices, or uneven spacing.

    With few slices the median gap can be wrong (0, 1, 3 has gaps 2, 4 and median 3), so the
    unit is the smallest gap (the median of the gaps within tolerance of it): when every gap is
    a whole multiple of it, slices are missing; otherwise the spacing is uneven.
    """
    tol = SPACING_TOLERANCE_MM
    unit = float(np.median(gaps[gaps <= gaps.min() + tol]))
    multiple = np.rint(gaps / unit)
    tail = "Re-export the complete series"
    if np.all(np.abs(gaps - multiple * unit) <= tol * multiple) and np.any(multiple >= 2):
        holes = np.flatnonzero(multiple >= 2)
        a = int(holes[0])
        n_missing = int(multiple[holes].sum() - holes.size)
        return (
            f"unequal slice spacing: expected {unit:.4f} mm between neighbouring slices (the "
            f"smallest gap of {_tag('ImagePositionPatient')} along the normal; every other gap "
            f"is a whole multiple of it), got {gaps[a]:.4f} mm between {frames[a].where} (at "
            f"{proj[a]:.4f} mm) and {frames[a + 1].where} (at {proj[a + 1]:.4f} mm) — "
            f"{int(multiple[a]) - 1} missing slice(s) between positions {proj[a]:.4f} and "
            f"{proj[a + 1]:.4f} mm; {n_missing} missing slice(s) in {holes.size} gap(s) in all. "
            + tail
        )
    spacing = float(np.median(gaps))
    bad = np.flatnonzero(np.abs(gaps - spacing) > tol)
    a = int(bad[0])
    return (
        f"unequal slice spacing: expected {spacing:.4f} mm between neighbouring slices (median "
        f"of {_tag('ImagePositionPatient')} along the normal), got {gaps[a]:.4f} mm between "
        f"{frames[a].where} (at {proj[a]:.4f} mm) and {frames[a + 1].where} (at "
        f"{proj[a + 1]:.4f} mm) — uneven spacing (gaps range {gaps.min():.4f} to "
        f"{gaps.max():.4f} mm, not whole multiples of one spacing); {bad.size} gap(s) off by "
        f"more than {tol} mm. " + tail
    )


def _decode(path: Path) -> tuple[Dataset, np.ndarray]:
    """Full read and pixel decode of one file; (dataset, raw stored values (frames, rows, cols))."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            preamble = pydicom.misc.is_dicom(path)
            ds = pydicom.dcmread(path, force=not preamble)
            if not preamble and "TransferSyntaxUID" not in ds.file_meta:
                # no file meta (old exporters): the encoding the parser found is the syntax
                implicit, little = ds.original_encoding
                ds.file_meta.TransferSyntaxUID = (
                    pydicom.uid.ImplicitVRLittleEndian
                    if implicit
                    else pydicom.uid.ExplicitVRLittleEndian
                    if little
                    else pydicom.uid.ExplicitVRBigEndian
                )
    except Exception as exc:
        raise DicomError(
            f"{path.name}: cannot be read ({type(exc).__name__}: {exc}); the file is probably "
            "truncated — copy it again or remove it"
        ) from exc
    for w in caught:
        if "end of file" in str(w.message).lower():
            raise DicomError(
                f"{path.name}: the file ends early ({w.message}): it is truncated — copy it "
                "again from the scanner/PACS or remove it"
            )
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if "PixelData" not in ds:
        raise DicomError(
            f"{path.name}: no {_tag('PixelData')}; the file is truncated or holds no image"
        )
    ts = pydicom.uid.UID(
        str(ds.file_meta.get("TransferSyntaxUID", pydicom.uid.ImplicitVRLittleEndian))
    )
    if not ts.is_transfer_syntax:
        kind = "a private" if ts.is_private else "an unknown"
        raise DicomError(
            f"{path.name}: cannot decode {_tag('PixelData')}: TransferSyntaxUID (0002,0010) "
            f"{ts} is {kind} transfer syntax that neither pydicom nor its plugins know; "
            "convert the series with the vendor's tool (or dcmtk/gdcm) to an uncompressed "
            "transfer syntax, e.g. Explicit VR Little Endian (1.2.840.10008.1.2.1)"
        )
    if int(ds.get("SamplesPerPixel", 1)) != 1:
        raise DicomError(
            f"{path.name}: {_tag('SamplesPerPixel')} = {ds.SamplesPerPixel}; expected 1 "
            "(greyscale MR magnitude image)"
        )
    frames = _n_frames(ds)
    bits_alloc = int(ds.get("BitsAllocated", 16))
    if not ts.is_compressed:
        expected = ds.Rows * ds.Columns * frames * bits_alloc // 8
        got = len(ds.PixelData)
        if got < expected:
            raise DicomError(
                f"{path.name}: {_tag('PixelData')} holds {got} bytes, expected {expected} "
                f"({ds.Rows}x{ds.Columns}x{frames} frames x {bits_alloc} bits): the file is "
                "truncated — copy it again from the scanner/PACS"
            )
    try:
        arr = ds.pixel_array
    except Exception as exc:
        missing_plugin = any(w in str(exc).lower() for w in ("plugin", "dependenc", "handler"))
        if ts.is_compressed and missing_plugin:
            raise DicomError(
                f"{path.name}: cannot decode {_tag('PixelData')} with transfer syntax "
                f"{ts.name} ({ts}): {type(exc).__name__}: {str(exc).splitlines()[0]} — "
                f"{_INSTALL_HINT}"
            ) from exc
        raise DicomError(
            f"{path.name}: cannot decode {_tag('PixelData')} ({ts.name}): "
            f"{type(exc).__name__}: {exc}; the data may be truncated or corrupt, or "
            "BitsAllocated/Rows/Columns may be wrong — copy the file again or re-export"
        ) from exc
    # pydicom 3 masks the bits above BitsStored (overlays) and sign-extends signed data itself
    arr = np.asarray(arr).reshape(frames, ds.Rows, ds.Columns).astype(np.int64)
    if ds.get("PhotometricInterpretation", "MONOCHROME2") == "MONOCHROME1":
        raise DicomError(
            f"{path.name}: PhotometricInterpretation (0028,0004) is MONOCHROME1 (inverted "
            "grey scale); expected MONOCHROME2 for MR magnitude data"
        )
    return ds, arr


def _stack(items: list[tuple[Path, Dataset]]) -> tuple[list[_Frame], float]:
    """Frames of one series' files, checked and sorted along n (headers only, no pixels)."""
    frames: list[_Frame] = []
    for f, ds in items:
        frames.extend(_frames_of(f, ds))
    return _check_and_sort(frames)


def read_series(
    path: str | os.PathLike | Iterable[str | os.PathLike],
    series_uid: str | None = None,
    *,
    recursive: bool = False,
) -> Volume:
    """Load one MR series (classic or Enhanced multi-frame) as a :class:`Volume`.

    Parameters
    ----------
    path : folder, single file, or iterable of files
        A folder is scanned for files of any name (``recursive=True`` descends into
        sub-folders); files that are not DICOM are skipped (and listed in the metadata).
    series_uid : str, optional
        SeriesInstanceUID to load; any problem with that series raises. Default: the largest
        (most images) MR series that is a valid 3D volume — every MR series is checked from
        its headers (geometry, one orientation, no duplicate positions, equal spacing) and
        invalid ones (e.g. a multi-echo 2D series, a localiser) are passed over. When the folder
        holds other series too, a :class:`SeriesSelectionWarning` names each with why it was
        not loaded (``metadata["other_series"][i]["status"]``); when none is valid,
        ``DicomError`` lists every series with its reason.
    recursive : bool
        Scan sub-folders as well.

    Returns
    -------
    Volume
        ``voxels`` (K, I, J) float32 after RescaleSlope/RescaleIntercept, sorted ascending along
        n = r × c; ``spacing_mm`` (Δk, Δr, Δc) with Δk from the positions; ``pcs_from_dcs``
        (4, 4) of eq. 23; ``metadata`` with ``series_uid``, ``description``, ``files`` (sorted
        slice order), ``frames`` ((file, frame) per slice), ``other_series``, ``patient_position``,
        ``manufacturer``, ``model``, ``field_strength_t``, ``transfer_syntax``,
        ``skipped_files`` and more.

    Raises
    ------
    DicomError
        No DICOM/MR files, unknown ``series_uid``, missing geometry tags, mixed orientations,
        matrix sizes or pixel spacings, duplicate positions, a single slice, unequal slice
        spacing (> 0.01 mm; the message says between which files), truncated files or pixel data
        that cannot be decoded (the message names the transfer syntax and the plugin to install).

    Examples
    --------
    >>> import tempfile
    >>> import numpy as np
    >>> from sunram_lab.imaging import Volume, pcs_from_dcs_matrix
    >>> geometry = pcs_from_dcs_matrix([1, 0, 0], [0, 1, 0], [-50, -50, 10], [2.0, 0.5, 0.5])
    >>> vol = Volume(np.ones((3, 4, 5)), [2.0, 0.5, 0.5], geometry)
    >>> folder = tempfile.mkdtemp()
    >>> from sunram_lab.imaging.dicom_writer import write_series  # the twin writes a small series
    >>> _ = write_series(vol, folder)
    >>> back = read_series(folder)
    >>> back.shape, back.spacing_mm.tolist()
    ((3, 4, 5), [2.0, 0.5, 0.5])
    >>> back.pcs_from_index([2, 0, 0]).tolist()   # slice 2 is 4 mm up the normal
    [-50.0, -50.0, 14.0]
    """
    files = _list_files(path, recursive)
    if not files:
        what = (
            f"{path}: the folder is empty"
            if isinstance(path, str | os.PathLike)
            else ("no files given")
        )
        raise DicomError(f"{what}; expected DICOM files of an MR series")
    skipped: list[str] = []
    skipped_reasons: dict[str, str] = {}
    series: dict[str, list[tuple[Path, Dataset]]] = {}
    non_mr: dict[str, str] = {}
    for f in files:
        if pydicom.misc.is_dicom(f):
            ds = _read_header(f)
        else:
            ds, why = _read_header_without_preamble(f)
            if ds is None:
                skipped.append(str(f))
                skipped_reasons[str(f)] = why
                continue
        sop = str(ds.get("SOPClassUID", "") or ds.file_meta.get("MediaStorageSOPClassUID", ""))
        if not sop:
            raise DicomError(
                f"{f.name}: has the DICM prefix but no MediaStorageSOPClassUID (0002,0002) or "
                "SOPClassUID (0008,0016): the file is truncated or corrupt — copy it again or "
                "remove it from the folder"
            )
        if sop in _MR_IMAGE_CLASSES:
            # pydicom stops quietly at the end of a cut file: an MR image without these is cut
            for name in ("SeriesInstanceUID", "Rows", "Columns"):
                if name not in ds:
                    raise DicomError(
                        f"{f.name}: MR image without {_tag(name)}: the file is truncated, "
                        "incomplete or stripped by an anonymiser — copy it again from the "
                        "scanner/PACS or remove it"
                    )
            series.setdefault(str(ds.SeriesInstanceUID), []).append((f, ds))
        elif "Rows" in ds and "SeriesInstanceUID" in ds:
            non_mr[str(ds.SeriesInstanceUID)] = str(ds.get("Modality", "?"))
        else:
            skipped.append(str(f))  # DICOMDIR, structured report, presentation state ...
            skipped_reasons[str(f)] = f"not an image (SOP class {sop})"
    if not series:
        extra = f" (found non-MR series: {sorted(set(non_mr.values()))})" if non_mr else ""
        listed = "; ".join(f"{Path(f).name}: {why}" for f, why in list(skipped_reasons.items())[:5])
        more = f" and {len(skipped_reasons) - 5} more" if len(skipped_reasons) > 5 else ""
        why_skipped = f". Skipped {len(skipped)} file(s): {listed}{more}" if skipped else ""
        raise DicomError(
            f"{path}: no MR image series among {len(files)} file(s){extra}; expected MR Image "
            f"Storage or Enhanced MR Image Storage files (Modality MR){why_skipped}"
        )
    sizes = {uid: sum(_n_frames(ds) for _, ds in items) for uid, items in series.items()}
    descriptions = {u: str(items[0][1].get("SeriesDescription", "")) for u, items in series.items()}
    # reason (None: a valid 3D volume) of every MR series that was validated
    reasons: dict[str, str | None] = {}
    if series_uid is not None:
        if series_uid not in series:
            raise DicomError(
                f"series_uid {series_uid!r} not found; the MR series here are: "
                + ", ".join(f"{u} ({sizes[u]} images)" for u in sorted(series))
            )
        chosen = series_uid
        frames, slice_spacing = _stack(series[chosen])  # strict: its own error, as is
    else:
        # validate every MR series (headers only) and load the largest valid 3D one
        stacks: dict[str, tuple[list[_Frame], float]] = {}
        errors: dict[str, DicomError] = {}
        for u in series:
            try:
                stacks[u] = _stack(series[u])
                reasons[u] = None
            except DicomError as exc:
                errors[u] = exc
                reasons[u] = str(exc)
        if not stacks:
            if len(series) == 1:
                raise next(iter(errors.values()))
            raise DicomError(
                f"{path}: none of the {len(series)} MR series is a valid 3D volume: "
                + "; ".join(
                    f"{u} ({descriptions[u]!r}, {sizes[u]} images): {reasons[u]}"
                    for u in sorted(series, key=lambda u: (-sizes[u], u))
                )
                + ". To see one series' error alone, give only its files (or a folder holding "
                "only them); in Python, read_series(path, series_uid=UID)"
            ) from next(iter(errors.values()))
        chosen = min(stacks, key=lambda u: (-sizes[u], u))
        frames, slice_spacing = stacks[chosen]

    def status(u: str) -> str:
        if u not in reasons:
            return "not checked (series_uid= was given)"
        if reasons[u] is None:
            return "valid 3D series, not loaded: fewer images"
        return f"rejected: {reasons[u]}"

    others = [
        {
            "series_uid": u,
            "description": descriptions[u],
            "n_images": sizes[u],
            "modality": "MR",
            "status": status(u),
        }
        for u in sorted(series)
        if u != chosen
    ] + [
        {
            "series_uid": u,
            "description": "",
            "n_images": None,
            "modality": m,
            "status": f"skipped: not MR (Modality {m})",
        }
        for u, m in sorted(non_mr.items())
    ]
    if others and series_uid is None:
        warnings.warn(
            f"{len(others) + 1} series found; loaded {chosen} "
            f"({descriptions[chosen]}, {sizes[chosen]} images), the largest valid 3D MR "
            "series; others: "
            + "; ".join(
                f"{o['series_uid']} ({o['description']}, {o['modality']}, "
                f"{o['n_images'] if o['n_images'] is not None else '?'} images) — {o['status']}"
                for o in others
            )
            + ". To load another, give only its files (or a folder holding only them); in "
            "Python, read_series(path, series_uid=UID)",
            SeriesSelectionWarning,
            stacklevel=2,
        )

    raw: dict[Path, tuple[Dataset, np.ndarray]] = {}
    for f, _ in series[chosen]:
        raw[f] = _decode(f)
    voxels = np.empty((len(frames), frames[0].rows, frames[0].columns), dtype=np.float32)
    for k, fr in enumerate(frames):
        stored = raw[fr.path][1][0 if fr.frame is None else fr.frame]
        voxels[k] = stored * fr.slope + fr.intercept
    first = frames[0]
    spacing = np.array([slice_spacing, *first.pixel_spacing_mm])
    pcs_from_dcs = pcs_from_dcs_matrix(first.row_dir, first.col_dir, first.position_mm, spacing)
    ds0 = raw[first.path][0]
    metadata: dict[str, Any] = {
        "series_uid": chosen,
        "study_uid": str(ds0.get("StudyInstanceUID", "")),
        "frame_of_reference_uid": str(ds0.get("FrameOfReferenceUID", "")),
        "description": str(ds0.get("SeriesDescription", "")),
        "series_number": ds0.get("SeriesNumber"),
        "files": list(dict.fromkeys(str(fr.path) for fr in frames)),
        "frames": [(str(fr.path), fr.frame) for fr in frames],
        "other_series": others,
        "skipped_files": skipped,
        "skipped_reasons": skipped_reasons,
        "patient_position": str(ds0.get("PatientPosition", "")),
        "manufacturer": str(ds0.get("Manufacturer", "")),
        "model": str(ds0.get("ManufacturerModelName", "")),
        "field_strength_t": (
            float(ds0.MagneticFieldStrength) if "MagneticFieldStrength" in ds0 else None
        ),
        "modality": str(ds0.get("Modality", "")),
        "sop_class_uid": str(ds0.get("SOPClassUID", "")),
        "transfer_syntax": str(ds0.file_meta.get("TransferSyntaxUID", "")),
        "multi_frame": first.frame is not None,
        # orthonormalised (c Gram-Schmidt'ed against r), as used for pcs_from_dcs
        "image_orientation_patient": np.r_[first.row_dir, first.col_dir].tolist(),
        "image_orientation_patient_raw": first.iop_raw.tolist(),
        "rescale_slope": sorted({fr.slope for fr in frames}),
        "rescale_intercept": sorted({fr.intercept for fr in frames}),
        # recorded for reference only; never used for geometry
        "slice_thickness_tag_mm": _maybe_float(ds0, "SliceThickness"),
        "spacing_between_slices_tag_mm": _maybe_float(ds0, "SpacingBetweenSlices"),
    }
    return Volume(voxels, spacing, pcs_from_dcs, metadata)


def _maybe_float(ds: Dataset, name: str) -> float | None:
    value = ds.get(name)
    if value is None:
        value = _functional(ds, 0, "PixelMeasuresSequence", name)
    try:
        return None if value is None else float(value)
    except (TypeError, ValueError):
        return None
