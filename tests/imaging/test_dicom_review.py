"""read_series: choosing among several series, rounded orientations, the missing-slice message,
an independent check of voxel positions against DICOM's own formula, Enhanced MR files written by
another tool (highdicom) and an unknown transfer syntax."""

from __future__ import annotations

import re
import shutil

import highdicom
import numpy as np
import pydicom
import pytest
from imaging_synth import edit, make_volume, oblique_rotation
from scipy import ndimage
from scipy.spatial.transform import Rotation

from sunram_lab import frames
from sunram_lab.errors import DicomError
from sunram_lab.imaging import SeriesSelectionWarning, Volume, read_series
from sunram_lab.imaging.dicom_writer import write_series

# ------------------------------------------------------------------------------ series choice


def _dual_echo(folder, rng, n_positions=30, uid="1.2.826.0.1.3680043.9.7.77"):
    """A 2D dual-echo series: two images (echo 1, echo 2) at each of ``n_positions``."""
    for echo in range(2):
        vol = make_volume(rng.uniform(0, 9, (n_positions, 8, 8)), (3.0, 1.0, 1.0))
        write_series(
            vol,
            folder,
            series_uid=uid,
            series_description="t2_tse_dual",
            filename_pattern=f"E{echo}_{{index:04d}}.dcm",
        )
    return uid


def test_largest_valid_3d_series_beats_a_larger_multi_echo_series(tmp_path, rng):
    """The reviewer's case: 40-slice 3D series + 60-image dual-echo 2D series (same positions)."""
    vol3d = make_volume(rng.integers(0, 100, (40, 8, 8)), (1.5, 1.0, 1.0))
    files = write_series(vol3d, tmp_path, series_description="t1_fl3d", filename_pattern="V{index}")
    uid3d = pydicom.dcmread(files[0]).SeriesInstanceUID
    echo_uid = _dual_echo(tmp_path, rng)
    with pytest.warns(SeriesSelectionWarning) as record:
        back = read_series(tmp_path)
    assert back.metadata["series_uid"] == uid3d
    np.testing.assert_array_equal(back.voxels, vol3d.voxels)
    message = str(record[0].message)
    assert echo_uid in message and "60 images" in message
    assert "rejected" in message and "same ImagePositionPatient" in message
    assert "series_uid=" in message
    (other,) = back.metadata["other_series"]
    assert other["series_uid"] == echo_uid
    assert other["status"].startswith("rejected: ") and "multi-echo" in other["status"]
    # asked for by UID, the invalid series is strict: its own error
    with pytest.raises(DicomError, match="have the same ImagePositionPatient"):
        read_series(tmp_path, series_uid=echo_uid)


def test_smaller_valid_series_is_reported_as_valid_but_smaller(tmp_path, rng):
    big = make_volume(rng.integers(0, 100, (6, 4, 5)), (2.0, 1.0, 1.0))
    small = make_volume(rng.integers(0, 100, (3, 4, 5)), (2.0, 1.0, 1.0))
    write_series(big, tmp_path, series_description="big", filename_pattern="a{index}")
    small_uid = pydicom.dcmread(
        write_series(small, tmp_path, series_description="small", filename_pattern="b{index}")[0]
    ).SeriesInstanceUID
    with pytest.warns(
        SeriesSelectionWarning, match=rf"{small_uid} \(small, MR, 3 images\) — valid"
    ):
        back = read_series(tmp_path)
    assert back.metadata["description"] == "big"
    assert back.metadata["other_series"][0]["status"].startswith("valid 3D series")


def test_no_valid_series_lists_every_series_with_its_reason(tmp_path, rng):
    echo_uid = _dual_echo(tmp_path, rng, n_positions=4)
    single = make_volume(rng.integers(0, 100, (1, 4, 5)), (2.0, 1.0, 1.0))
    single_file = write_series(single, tmp_path, series_description="loc", filename_pattern="L")[0]
    single_uid = pydicom.dcmread(single_file).SeriesInstanceUID
    with pytest.raises(DicomError) as info:
        read_series(tmp_path)
    msg = str(info.value)
    assert "none of the 2 MR series is a valid 3D volume" in msg
    assert f"{echo_uid} ('t2_tse_dual', 8 images): " in msg and "same ImagePositionPatient" in msg
    assert f"{single_uid} ('loc', 1 images): " in msg and "single slice" in msg
    assert "series_uid=" in msg


def test_non_mr_series_is_listed_as_skipped(tmp_path, rng, integer_volume):
    write_series(integer_volume, tmp_path / "mr")
    ct_files = write_series(integer_volume, tmp_path / "ct", series_uid="1.2.826.0.1.3680043.9.7.5")

    def to_ct(ds):
        ds.Modality = "CT"
        ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = pydicom.uid.CTImageStorage

    for f in ct_files:
        edit(f, to_ct)
    with pytest.warns(SeriesSelectionWarning, match=r"skipped: not MR \(Modality CT\)"):
        read_series(tmp_path, recursive=True)


# ------------------------------------------------------------------------------ orientation


def _oblique_rounded_series(folder, rng, decimals=5):
    """An oblique series whose IOP is rounded to ``decimals`` and IPP to 4 (as scanners do)."""
    theta, phi = np.radians(17.3), np.radians(8.1)
    r = np.array([np.cos(theta), np.sin(theta), 0.0])
    c = np.array([-np.sin(theta) * np.cos(phi), np.cos(theta) * np.cos(phi), np.sin(phi)])
    rot = np.stack([r, c, np.cross(r, c)], axis=1)
    vol = make_volume(rng.uniform(0, 100, (6, 5, 7)), (2.0, 0.7, 0.9), rot)
    files = write_series(vol, folder)

    def round_geometry(ds):
        ds.ImageOrientationPatient = [
            f"{float(x):.{decimals}f}" for x in ds.ImageOrientationPatient
        ]
        ds.ImagePositionPatient = [f"{float(x):.4f}" for x in ds.ImagePositionPatient]

    for f in files:
        edit(f, round_geometry)
    return vol, files


def test_rounded_oblique_iop_reads_orthonormal_and_writes_back(tmp_path, rng):
    vol, files = _oblique_rounded_series(tmp_path / "a", rng)
    raw = [float(x) for x in pydicom.dcmread(files[0]).ImageOrientationPatient]
    assert abs(np.dot(raw[:3], raw[3:])) > 1e-7  # the rounding really broke orthogonality
    back = read_series(tmp_path / "a")
    lin = back.pcs_from_dcs[:3, :3]
    np.testing.assert_allclose(lin.T @ lin, np.eye(3), atol=1e-12)
    assert back.metadata["image_orientation_patient_raw"] == raw
    np.testing.assert_allclose(back.pcs_from_dcs, vol.pcs_from_dcs, atol=5e-4)
    write_series(back, tmp_path / "b")  # failed before: "must have orthonormal columns"
    again = read_series(tmp_path / "b")
    np.testing.assert_allclose(again.pcs_from_dcs, back.pcs_from_dcs, atol=1e-6)
    np.testing.assert_allclose(again.voxels, back.voxels, atol=again.metadata["rescale_slope"][0])


def test_iop_not_quite_orthogonal_within_tolerance_round_trips(tmp_path, integer_volume):
    files = write_series(integer_volume, tmp_path / "a")
    for f in files:
        edit(f, lambda ds: setattr(ds, "ImageOrientationPatient", [1, 0, 0, 0.0008, 1, 0]))
    back = read_series(tmp_path / "a")
    r, c = back.pcs_from_dcs[:3, 2], back.pcs_from_dcs[:3, 1]
    np.testing.assert_allclose(r, [1, 0, 0], atol=1e-12)  # r kept, c made orthogonal to it
    assert abs(r @ c) < 1e-12
    write_series(back, tmp_path / "b")
    np.testing.assert_array_equal(read_series(tmp_path / "b").voxels, integer_volume.voxels)


def test_writer_accepts_what_the_reader_accepts_and_still_rejects_shear(tmp_path, integer_volume):
    m = integer_volume.pcs_from_dcs.copy()
    m[:3, 1] += 5e-4 * m[:3, 2]  # c tilted towards r by 5e-4: within the reader's tolerance
    write_series(Volume(integer_volume.voxels, integer_volume.spacing_mm, m), tmp_path / "ok")
    m[:3, 1] += 0.05 * m[:3, 2]
    with pytest.raises(DicomError, match="orthonormal columns"):
        write_series(Volume(integer_volume.voxels, integer_volume.spacing_mm, m), tmp_path / "no")


# ------------------------------------------------------------------------------ slice spacing


def _axial(folder, rng, n=4, spacing=2.0):
    vol = make_volume(rng.integers(0, 100, (n, 5, 7)), (spacing, 1.0, 1.0))
    return write_series(vol, folder)


def test_missing_slice_among_few_is_named_with_the_true_spacing(tmp_path, rng):
    """Slices 0, 2, 3 of 2 mm: gaps 4 and 2, median 3 — the message must say 2 mm, 1 missing."""
    files = _axial(tmp_path, rng)
    files[1].unlink()
    with pytest.raises(
        DicomError,
        match=r"expected 2\.0000 mm .*smallest gap.*got 4\.0000 mm between IM_0000\.dcm \(at "
        r"12\.5000 mm\) and IM_0002\.dcm \(at 16\.5000 mm\) — 1 missing slice\(s\) between "
        r"positions 12\.5000 and 16\.5000 mm",
    ):
        read_series(tmp_path)


def test_two_holes_are_counted(tmp_path, rng):
    files = _axial(tmp_path, rng, n=8)
    for k in (1, 4, 5):
        files[k].unlink()
    with pytest.raises(DicomError, match=r"3 missing slice\(s\) in 2 gap\(s\) in all"):
        read_series(tmp_path)


def test_uneven_spacing_that_is_not_a_missing_slice(tmp_path, rng):
    files = _axial(tmp_path, rng, n=3)
    edit(files[2], lambda ds: setattr(ds, "ImagePositionPatient", [-40, 25, 12.5 + 5.0]))
    with pytest.raises(
        DicomError, match=r"uneven spacing \(gaps range 2\.0000 to 3\.0000 mm, not whole multiples"
    ) as info:
        read_series(tmp_path)
    assert "missing" not in str(info.value)


# ------------------------------------------------------------------------------ positions


def _dicom_formula_positions(path, rows, cols):
    """PS3.3 C.7.6.2.1.1, written from the standard, not from the package:

    P(i, j) = S + X·Δi·i + Y·Δj·j, with S = ImagePositionPatient, X = IOP[0:3] (row direction),
    Y = IOP[3:6] (column direction), i the column index, j the row index, Δi = PixelSpacing[1]
    (column spacing) and Δj = PixelSpacing[0] (row spacing).
    """
    ds = pydicom.dcmread(path)
    S = np.array([float(v) for v in ds.ImagePositionPatient])
    iop = np.array([float(v) for v in ds.ImageOrientationPatient])
    X, Y = iop[:3], iop[3:]
    delta_j, delta_i = (float(v) for v in ds.PixelSpacing)
    i = cols[None, :, None]
    j = rows[:, None, None]
    return S + X * delta_i * i + Y * delta_j * j, ds


def test_oblique_shuffled_anisotropic_twin_of_an_axial_series(tmp_path, rng):
    """One world object, f(p) = a·p + b in PCS, scanned twice: a clean axial isotropic series and
    an oblique, anisotropic, non-square series written slice-reversed with shuffled names and
    InstanceNumbers. Every voxel of the oblique series is placed by DICOM's formula (computed
    here from the tags), carries f there, and equals the axial series interpolated there."""
    a_coef, b_coef = np.array([0.3, -0.7, 1.1]), 50.0

    def world(p):
        return p @ a_coef + b_coef

    axial_shape, axial_spacing = (30, 32, 34), (1.5, 1.5, 1.5)
    grid = make_volume(np.zeros(axial_shape), axial_spacing)
    idx = np.stack(np.meshgrid(*map(np.arange, axial_shape), indexing="ij"), -1)
    axial = make_volume(world(grid.pcs_from_index(idx)), axial_spacing)
    np.testing.assert_allclose(axial.pcs_from_dcs[:3, :3], [[0, 0, 1], [0, 1, 0], [1, 0, 0]])

    rot = oblique_rotation()
    ob_shape, ob_spacing = (6, 9, 11), np.array([2.5, 0.8, 1.1])
    lin = np.stack([np.cross(rot[:, 0], rot[:, 1]), rot[:, 1], rot[:, 0]], axis=1)  # (n, c, r)
    # reversed slice axis (k runs against r × c), centred on the axial volume
    lin[:, 0] *= -1
    origin = axial.centre_pcs_mm - lin @ ((np.array(ob_shape) - 1) * ob_spacing / 2)
    ob_grid = Volume(np.zeros(ob_shape), ob_spacing, frames.make_transform(lin, origin))
    ob_idx = np.stack(np.meshgrid(*map(np.arange, ob_shape), indexing="ij"), -1)
    oblique = Volume(world(ob_grid.pcs_from_index(ob_idx)), ob_spacing, ob_grid.pcs_from_dcs)

    write_series(axial, tmp_path / "axial")
    files = write_series(oblique, tmp_path / "raw")
    messy = tmp_path / "oblique"
    messy.mkdir()
    for no, k in enumerate(rng.permutation(len(files))):
        dst = messy / f"{rng.integers(1 << 40):x}"
        shutil.copy(files[k], dst)
        edit(dst, lambda ds, no=no: setattr(ds, "InstanceNumber", no + 1))
    a = read_series(tmp_path / "axial")
    b = read_series(messy)
    slope = max(a.metadata["rescale_slope"][0], b.metadata["rescale_slope"][0])

    rows, cols = np.arange(ob_shape[1]), np.arange(ob_shape[2])
    rc = np.stack(np.meshgrid(rows, cols, indexing="ij"), -1)
    for k, f in enumerate(b.metadata["files"]):
        expected, ds = _dicom_formula_positions(f, rows, cols)
        index = np.concatenate([np.full(rc.shape[:-1] + (1,), k), rc], axis=-1)
        np.testing.assert_allclose(b.pcs_from_index(index), expected, atol=1e-6)
        stored = ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        np.testing.assert_allclose(b.voxels[k], stored, atol=1e-3)
        np.testing.assert_allclose(b.voxels[k], world(expected), atol=slope)
        # the same world: the axial twin, interpolated at these positions (exact: f is linear)
        at = a.index_from_dcs(frames.apply(a.dcs_from_pcs, expected))
        assert np.all((at >= 0) & (at <= np.array(a.shape) - 1))  # inside its voxel centres
        sampled = ndimage.map_coordinates(a.voxels, np.moveaxis(at, -1, 0), order=1)
        np.testing.assert_allclose(b.voxels[k], sampled, atol=2 * slope + 1e-3)
    # sorted ascending along n = r × c although written reversed and shuffled
    normal = np.cross(b.pcs_from_dcs[:3, 2], b.pcs_from_dcs[:3, 1])
    heights = [pydicom.dcmread(f).ImagePositionPatient for f in b.metadata["files"]]
    assert np.all(np.diff([np.array(h, float) @ normal for h in heights]) > 0)


# ------------------------------------------------------------------------------ real files


# Enhanced MR written by another tool: highdicom's Legacy Converted Enhanced MR Image, built
# from single-frame MR datasets written here field by field with pydicom (not our writer).
# pydicom-data's emri_small*.dcm were considered: they are Enhanced MR, but carry no
# functional groups at all (no PlanePositionSequence, PlaneOrientationSequence or
# PixelMeasuresSequence), so no geometry can be checked against them.

_ENH_ROT = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()  # oblique
_ENH_SPACING_MM = (2.5, 0.8, 1.1)  # slice, row, column: anisotropic
_ENH_ORIGIN_MM = np.array([-40.0, 25.0, 12.0])


def _legacy_mr_slices(rng, n=7, rows=9, cols=11, per_frame_rescale=False):
    """Single-frame MR datasets (shuffled) and the expected (K, I, J) values, sorted along n."""
    from pydicom.dataset import Dataset, FileMetaDataset

    r, c = _ENH_ROT[:, 0], _ENH_ROT[:, 1]
    normal = np.cross(r, c)
    dk, drow, dcol = _ENH_SPACING_MM
    stored = rng.integers(0, 4000, (n, rows, cols)).astype(np.uint16)
    intercepts = -10.0 + 3.0 * np.arange(n) if per_frame_rescale else np.full(n, -10.0)
    uid = "1.2.826.0.1.3680043.9.7.80"
    out = []
    for k in rng.permutation(n):
        ds = Dataset()
        ds.file_meta = FileMetaDataset()
        ds.file_meta.TransferSyntaxUID = pydicom.uid.ExplicitVRLittleEndian
        ds.SOPClassUID = pydicom.uid.MRImageStorage
        ds.SOPInstanceUID = f"{uid}.4.{k + 1}"
        ds.StudyInstanceUID, ds.SeriesInstanceUID = f"{uid}.1", f"{uid}.2"
        ds.FrameOfReferenceUID = f"{uid}.3"
        ds.Modality, ds.Manufacturer, ds.ImageType = "MR", "test", ["ORIGINAL", "PRIMARY"]
        ds.PatientID, ds.PatientName, ds.PatientBirthDate, ds.PatientSex = "P", "Phantom^Q", "", "O"
        ds.StudyDate, ds.StudyTime, ds.StudyID = "20240101", "120000", "1"
        ds.AccessionNumber, ds.ReferringPhysicianName = "", ""
        ds.SeriesNumber, ds.InstanceNumber = 3, int(k) + 1
        ds.ImageOrientationPatient = [f"{v:.6f}" for v in np.r_[r, c]]
        ds.ImagePositionPatient = [f"{v:.4f}" for v in _ENH_ORIGIN_MM + k * dk * normal]
        ds.PixelSpacing, ds.SliceThickness = [drow, dcol], dk
        ds.Rows, ds.Columns, ds.SamplesPerPixel = rows, cols, 1
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.RescaleSlope, ds.RescaleIntercept = "0.5", f"{intercepts[k]:g}"
        ds.PixelData = stored[k].tobytes()
        out.append(ds)
    return out, stored * 0.5 + intercepts[:, None, None]


@pytest.mark.parametrize(
    "transfer_syntax",
    [pydicom.uid.ExplicitVRLittleEndian, pydicom.uid.RLELossless, pydicom.uid.JPEGLSLossless],
)
@pytest.mark.parametrize("per_frame_rescale", [False, True])
def test_enhanced_mr_written_by_highdicom(tmp_path, rng, transfer_syntax, per_frame_rescale):
    """Geometry (per-frame PlanePositionSequence, shared orientation and pixel measures) and
    rescaled values of a multi-frame file written by highdicom, against DICOM's own formula
    P(k, i, j) = IPP_k + j·Δc·r + i·Δr·c on the single-frame sources."""
    legacy, expected = _legacy_mr_slices(rng, per_frame_rescale=per_frame_rescale)
    enhanced = highdicom.legacy.LegacyConvertedEnhancedMRImage(
        legacy,
        series_instance_uid="1.2.826.0.1.3680043.9.7.81",
        series_number=4,
        sop_instance_uid="1.2.826.0.1.3680043.9.7.82",
        instance_number=1,
        transfer_syntax_uid=transfer_syntax,
        include_dimension_index=False,  # keep the shuffled frame order
    )
    enhanced.save_as(tmp_path / "enhanced.dcm")
    ds = pydicom.dcmread(tmp_path / "enhanced.dcm")
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.4.4" and int(ds.NumberOfFrames) == 7
    assert "PlanePositionSequence" in ds.PerFrameFunctionalGroupsSequence[0]
    vol = read_series(tmp_path / "enhanced.dcm")
    assert vol.shape == (7, 9, 11)
    np.testing.assert_allclose(vol.spacing_mm, _ENH_SPACING_MM, atol=1e-3)
    np.testing.assert_array_equal(vol.voxels, expected.astype(np.float32))
    rows, cols = np.arange(9), np.arange(11)
    i, j = np.meshgrid(rows, cols, indexing="ij")
    for src in legacy:
        k = int(src.InstanceNumber) - 1  # written at origin + k·Δk·n: sorted index k
        ipp = np.array([float(v) for v in src.ImagePositionPatient])
        iop = np.array([float(v) for v in src.ImageOrientationPatient])
        dicom = ipp + (j * 1.1)[..., None] * iop[:3] + (i * 0.8)[..., None] * iop[3:]
        index = np.stack([np.full_like(i, k), i, j], axis=-1)
        np.testing.assert_allclose(vol.pcs_from_index(index), dicom, atol=1e-3)


# ------------------------------------------------------------------------------ decoding


def test_unknown_private_transfer_syntax_cannot_be_decoded(series_dir):
    """A transfer syntax no plugin can know (the JPEG-LS test removes a known one's plugin)."""
    folder, files, _ = series_dir
    private = "1.2.826.0.1.3680043.9.7.999.1"
    edit(files[1], lambda ds: setattr(ds.file_meta, "TransferSyntaxUID", private))
    with pytest.raises(
        DicomError,
        match=r"IM_0001\.dcm: cannot decode PixelData \(7FE0,0010\): TransferSyntaxUID "
        r"\(0002,0010\) " + re.escape(private) + " is a private transfer syntax",
    ):
        read_series(folder)


# -- files without the preamble, stray files (issue: errors that keep their reason) ----------


def _strip_preamble(path):
    """An old exporter's file: the dataset without the 128-byte preamble, prefix or file meta."""
    from pydicom.filebase import DicomBytesIO
    from pydicom.filewriter import write_dataset

    ds = pydicom.dcmread(path)
    buffer = DicomBytesIO()
    buffer.is_little_endian, buffer.is_implicit_VR = True, True
    write_dataset(buffer, ds)
    path.write_bytes(buffer.getvalue())


def test_files_without_the_preamble_are_read(tmp_path, integer_volume):
    files = write_series(integer_volume, tmp_path / "old")
    for f in files:
        _strip_preamble(f)
    assert not pydicom.misc.is_dicom(files[0])
    back = read_series(tmp_path / "old")
    np.testing.assert_array_equal(back.voxels, integer_volume.voxels)
    np.testing.assert_allclose(back.pcs_from_dcs, integer_volume.pcs_from_dcs, atol=1e-6)
    assert back.metadata["skipped_files"] == []


def test_stray_files_are_skipped_with_their_reason(tmp_path, integer_volume):
    write_series(integer_volume, tmp_path)
    (tmp_path / "notes.dcm").write_text("scan protocol: t1_fl3d_tra\n" * 20)
    (tmp_path / "empty.dcm").write_bytes(b"")
    back = read_series(tmp_path)
    reasons = back.metadata["skipped_reasons"]
    assert {p.split("/")[-1] for p in back.metadata["skipped_files"]} == {"notes.dcm", "empty.dcm"}
    assert reasons[str(tmp_path / "empty.dcm")] == "empty file"
    assert reasons[str(tmp_path / "notes.dcm")].startswith("not DICOM")


def test_a_refused_folder_says_which_files_were_skipped_and_why(tmp_path):
    (tmp_path / "notes.dcm").write_text("not an image\n" * 20)
    (tmp_path / "empty.dcm").write_bytes(b"")
    with pytest.raises(DicomError, match=r"Skipped 2 file\(s\): empty.dcm: empty file; notes.dcm"):
        read_series(tmp_path)
