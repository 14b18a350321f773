"""read_series / write_series / write_enhanced: round trips, geometry, and every rejected input."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pydicom
import pytest
from imaging_synth import edit, make_volume, oblique_rotation, stack_from_testfile

from sunram_lab import frames
from sunram_lab.errors import DicomError
from sunram_lab.imaging import SeriesSelectionWarning, Volume, read_series
from sunram_lab.imaging.dicom_writer import write_enhanced, write_series

POSITION_TOL_MM = 1e-6


def _slope(volume: Volume) -> float:
    return volume.metadata["rescale_slope"][0]


def _assert_same_world(a: Volume, b: Volume, value_atol: float) -> None:
    """Every voxel of ``b`` sits at a voxel centre of ``a`` with the same value."""
    idx_b = np.stack(np.meshgrid(*map(np.arange, b.shape), indexing="ij"), axis=-1)
    pcs = b.pcs_from_index(idx_b)
    idx_a = a.index_from_dcs(frames.apply(a.dcs_from_pcs, pcs))
    np.testing.assert_allclose(idx_a, np.rint(idx_a), atol=1e-6)
    idx_a = np.rint(idx_a).astype(int)
    np.testing.assert_allclose(
        a.voxels[idx_a[..., 0], idx_a[..., 1], idx_a[..., 2]], b.voxels, atol=value_atol
    )


# ------------------------------------------------------------------------------ round trips


def test_round_trip_oblique_anisotropic(series_dir):
    folder, files, vol = series_dir
    back = read_series(folder)
    assert back.shape == vol.shape
    np.testing.assert_allclose(back.spacing_mm, vol.spacing_mm, atol=1e-9)
    np.testing.assert_allclose(back.pcs_from_dcs, vol.pcs_from_dcs, atol=POSITION_TOL_MM)
    np.testing.assert_allclose(back.voxels, vol.voxels, atol=_slope(back) / 2 + 1e-4)
    assert back.metadata["files"] == [str(f) for f in files]
    assert back.metadata["manufacturer"] == "SIEMENS"
    assert back.metadata["model"] == "MAGNETOM Aera"
    assert back.metadata["field_strength_t"] == 1.5
    assert back.metadata["patient_position"] == "HFP"
    assert back.metadata["other_series"] == []
    assert back.voxels.dtype == np.float32


def test_written_files_are_valid_mr_image_storage(series_dir):
    folder, files, vol = series_dir
    ds = pydicom.dcmread(files[2])
    assert ds.file_meta.MediaStorageSOPClassUID == pydicom.uid.MRImageStorage
    assert ds.SOPClassUID == pydicom.uid.MRImageStorage
    assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
    np.testing.assert_allclose(
        [float(v) for v in ds.ImagePositionPatient], vol.pcs_from_index([2, 0, 0]), atol=1e-6
    )
    assert float(ds.SliceThickness) == pytest.approx(2.5)
    assert float(ds.SpacingBetweenSlices) == pytest.approx(2.5)
    assert [float(v) for v in ds.PixelSpacing] == pytest.approx([0.8, 1.1])
    assert float(ds.RescaleSlope) > 0
    assert ds.Rows == 9 and ds.Columns == 11
    assert ds.Modality == "MR" and ds.Manufacturer == "SIEMENS"


def test_integer_data_stored_without_rescale(tmp_path, integer_volume):
    write_series(integer_volume, tmp_path)
    back = read_series(tmp_path)
    assert back.metadata["rescale_slope"] == [1.0]
    np.testing.assert_array_equal(back.voxels, integer_volume.voxels)


def test_rescale_slope_intercept_applied(tmp_path, integer_volume):
    files = write_series(integer_volume, tmp_path)

    def rescale(ds):
        ds.RescaleSlope = "0.5"
        ds.RescaleIntercept = "-100"

    for f in files:
        edit(f, rescale)
    back = read_series(tmp_path)
    np.testing.assert_allclose(back.voxels, integer_volume.voxels * 0.5 - 100, atol=1e-4)


def test_bits_stored_12_masks_high_bits(tmp_path, integer_volume):
    files = write_series(integer_volume, tmp_path, bits_stored=12)

    def dirty_high_bits(ds):
        arr = np.frombuffer(ds.PixelData, dtype="<u2") | np.uint16(0xF000)
        ds.PixelData = arr.tobytes()

    for f in files:
        edit(f, dirty_high_bits)
    assert pydicom.dcmread(files[0]).BitsStored == 12
    np.testing.assert_array_equal(read_series(tmp_path).voxels, integer_volume.voxels)


@pytest.mark.parametrize(
    ("name", "row_dir", "col_dir", "plane_name"),
    [
        ("axial", (1, 0, 0), (0, 1, 0), "axial"),
        ("sagittal", (0, 1, 0), (0, 0, -1), "sagittal"),
        ("coronal", (1, 0, 0), (0, 0, -1), "coronal"),
    ],
)
def test_standard_orientations(tmp_path, rng, name, row_dir, col_dir, plane_name):
    from sunram_lab.imaging import anatomical_name

    rot = np.stack([row_dir, col_dir, np.cross(row_dir, col_dir)], axis=1).astype(float)
    vol = make_volume(rng.integers(0, 1000, (4, 6, 5)), (2.0, 0.5, 0.75), rot)
    write_series(vol, tmp_path)
    back = read_series(tmp_path)
    np.testing.assert_allclose(back.pcs_from_dcs, vol.pcs_from_dcs, atol=POSITION_TOL_MM)
    np.testing.assert_array_equal(back.voxels, vol.voxels)
    assert anatomical_name(back, "yz") == plane_name


def test_shuffled_names_and_instance_numbers(tmp_path, series_dir, rng):
    folder, files, vol = series_dir
    clean = read_series(folder)
    messy = tmp_path / "messy"
    messy.mkdir()
    perm = rng.permutation(len(files))
    for new_no, k in enumerate(perm):
        dst = messy / f"{rng.integers(1e9):x}"  # random name, no extension
        shutil.copy(files[k], dst)

        def scramble(ds, no=new_no):
            ds.InstanceNumber = no + 1  # out of spatial order
            ds.SliceLocation = "0"  # lies
            ds.SliceThickness = "7.0"  # lies

        edit(dst, scramble)
    (messy / "README.txt").write_text("not DICOM")
    (messy / "notes.dcm").write_bytes(b"\x00" * 300)
    back = read_series(messy)
    np.testing.assert_allclose(back.pcs_from_dcs, clean.pcs_from_dcs, atol=POSITION_TOL_MM)
    np.testing.assert_array_equal(back.voxels, clean.voxels)
    assert len(back.metadata["skipped_files"]) == 2


@pytest.mark.parametrize("oblique", [False, True], ids=["axial", "oblique"])
def test_permuted_flipped_twin_has_same_world(tmp_path, rng, oblique):
    """A shuffled, re-oriented (axes permuted and flipped) series of the same voxels gives the
    same PCS position for every voxel as its clean twin."""
    rot = oblique_rotation() if oblique else np.eye(3)
    spacing = np.array([2.5, 0.8, 1.1])
    data = rng.integers(0, 4096, size=(6, 9, 11))
    twin = make_volume(data, spacing, rot)
    # re-stored: B axis b is twin axis perm[b], flipped where flip[b]
    perm, flip = (2, 0, 1), (True, False, True)
    b_vox = data.transpose(perm)
    for b, f in enumerate(flip):
        if f:
            b_vox = np.flip(b_vox, axis=b)
    shape_a = np.array(data.shape)
    p = np.zeros((3, 3))
    off = np.zeros(3)
    for b, a in enumerate(perm):
        p[a, b] = -1.0 if flip[b] else 1.0
        off[a] = shape_a[a] - 1 if flip[b] else 0
    spacing_b = spacing[list(perm)]
    lin = twin.pcs_from_dcs[:3, :3] @ np.diag(spacing) @ p @ np.diag(1 / spacing_b)
    origin = frames.apply(twin.pcs_from_dcs, off * spacing)
    b_geom = frames.make_transform(lin, origin)
    restored = Volume(b_vox.astype(np.float32), spacing_b, b_geom)
    files = write_series(restored, tmp_path / "b")
    for f, k in zip(files, rng.permutation(len(files)), strict=True):
        edit(f, lambda ds, k=k: setattr(ds, "InstanceNumber", int(k) + 1))
    write_series(twin, tmp_path / "a")
    a, b = read_series(tmp_path / "a"), read_series(tmp_path / "b")
    assert b.shape == tuple(data.shape[i] for i in perm)
    _assert_same_world(a, b, value_atol=0)
    np.testing.assert_allclose(
        np.linalg.det(b.pcs_from_dcs[:3, :3]), -1.0, atol=1e-9
    )  # contract: DCS axes (n, c, r), n = r × c


def test_volume_with_reversed_slice_axis_is_written_canonically(tmp_path, oblique_volume):
    v = oblique_volume
    lin = v.pcs_from_dcs[:3, :3] @ np.diag([-1.0, 1.0, 1.0])
    origin = v.pcs_from_index([v.shape[0] - 1, 0, 0])
    reversed_vol = Volume(v.voxels[::-1].copy(), v.spacing_mm, frames.make_transform(lin, origin))
    write_series(reversed_vol, tmp_path)
    back = read_series(tmp_path)
    np.testing.assert_allclose(back.pcs_from_dcs, v.pcs_from_dcs, atol=POSITION_TOL_MM)
    np.testing.assert_allclose(back.voxels, v.voxels, atol=_slope(back) / 2 + 1e-4)


def test_list_of_files_and_single_file_argument(series_dir):
    folder, files, vol = series_dir
    back = read_series(list(reversed(files)))
    np.testing.assert_allclose(back.pcs_from_dcs, vol.pcs_from_dcs, atol=POSITION_TOL_MM)


def test_recursive_folder(tmp_path, oblique_volume):
    write_series(oblique_volume, tmp_path / "a" / "b")
    with pytest.raises(DicomError, match="empty"):
        read_series(tmp_path / "a")
    assert read_series(tmp_path, recursive=True).shape == oblique_volume.shape


# ------------------------------------------------------------------------------ several series


def test_several_series_picks_largest_and_warns(tmp_path, oblique_volume, integer_volume):
    write_series(oblique_volume, tmp_path, series_description="big", filename_pattern="a{index}")
    small_files = write_series(
        integer_volume, tmp_path, series_description="small", filename_pattern="b{index}"
    )
    small_uid = pydicom.dcmread(small_files[0]).SeriesInstanceUID
    with pytest.warns(SeriesSelectionWarning, match=small_uid):
        back = read_series(tmp_path)
    assert back.metadata["description"] == "big"
    assert [o["series_uid"] for o in back.metadata["other_series"]] == [small_uid]
    assert back.metadata["other_series"][0]["description"] == "small"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        chosen = read_series(tmp_path, series_uid=small_uid)
    np.testing.assert_array_equal(chosen.voxels, integer_volume.voxels)
    assert chosen.metadata["other_series"][0]["description"] == "big"


def test_unknown_series_uid(series_dir):
    with pytest.raises(DicomError, match=r"series_uid '1\.2\.3' not found.*6 images"):
        read_series(series_dir[0], series_uid="1.2.3")


# ------------------------------------------------------------------------------ Enhanced MR


@pytest.mark.parametrize("per_frame", [False, True], ids=["shared", "per-frame"])
def test_enhanced_round_trip_shuffled_frames(tmp_path, oblique_volume, rng, per_frame):
    path = write_enhanced(
        oblique_volume,
        tmp_path / "enh" / "IMG",
        frame_order=rng.permutation(oblique_volume.shape[0]),
        per_frame_geometry=per_frame,
    )
    ds = pydicom.dcmread(path)
    assert ds.SOPClassUID == pydicom.uid.EnhancedMRImageStorage
    assert int(ds.NumberOfFrames) == 6
    back = read_series(path)
    assert back.metadata["multi_frame"]
    np.testing.assert_allclose(back.pcs_from_dcs, oblique_volume.pcs_from_dcs, atol=1e-6)
    np.testing.assert_allclose(back.voxels, oblique_volume.voxels, atol=_slope(back) / 2 + 1e-4)
    np.testing.assert_allclose(back.spacing_mm, oblique_volume.spacing_mm, atol=1e-9)


def test_enhanced_per_frame_rescale_overrides_shared(tmp_path, integer_volume):
    path = write_enhanced(integer_volume, tmp_path / "e.dcm")

    def per_frame_slope(ds):
        item = pydicom.Dataset()
        item.RescaleSlope = "2"
        item.RescaleIntercept = "10"
        ds.PerFrameFunctionalGroupsSequence[0].PixelValueTransformationSequence = [item]

    edit(path, per_frame_slope)
    back = read_series(path)
    np.testing.assert_allclose(back.voxels[0], integer_volume.voxels[0] * 2 + 10)
    np.testing.assert_array_equal(back.voxels[1:], integer_volume.voxels[1:])


def test_enhanced_missing_plane_position(tmp_path, integer_volume):
    path = write_enhanced(integer_volume, tmp_path / "e.dcm")
    edit(path, lambda ds: delattr(ds.PerFrameFunctionalGroupsSequence[2], "PlanePositionSequence"))
    with pytest.raises(DicomError, match=r"e\.dcm frame 3: missing ImagePositionPatient"):
        read_series(path)


# ------------------------------------------------------------------------------ pydicom's files

READABLE = [
    "MR_small.dcm",
    "MR_small_implicit.dcm",
    "MR_small_bigendian.dcm",
    "MR_small_expb.dcm",
    "MR_small_padded.dcm",
    "MR_small_RLE.dcm",
    "MR_small_jp2klossless.dcm",  # decoded by Pillow (a matplotlib dependency)
]


def test_pydicom_single_slice_file_is_rejected():
    path = pydicom.data.get_testdata_file("MR_small.dcm")
    with pytest.raises(DicomError, match=r"MR_small\.dcm: the series has a single slice"):
        read_series(path)


@pytest.mark.filterwarnings("ignore:The pixel data is 8320 bytes long:UserWarning")
@pytest.mark.parametrize("name", READABLE)
def test_pydicom_mr_small_transfer_syntaxes_load(tmp_path, name):
    files = stack_from_testfile(name, tmp_path)
    back = read_series(tmp_path)
    reference = pydicom.dcmread(pydicom.data.get_testdata_file("MR_small.dcm")).pixel_array
    assert back.shape == (3, 64, 64)
    for k in range(3):
        np.testing.assert_array_equal(back.voxels[k], reference)
    np.testing.assert_allclose(back.spacing_mm, [2.0, 0.3125, 0.3125], atol=1e-9)
    ds = pydicom.dcmread(files[0])
    np.testing.assert_allclose(
        back.pcs_from_dcs[:3, 3], [float(v) for v in ds.ImagePositionPatient], atol=1e-9
    )


def test_pydicom_jpeg_ls_without_plugin_names_syntax_and_fix(tmp_path, monkeypatch):
    """Runs whether or not a JPEG-LS plugin is installed (the test extra brings pyjpegls):
    pydicom's JPEG-LS decoder is given no available plugin for the test."""
    from pydicom.pixels.decoders import JPEGLSLosslessDecoder

    monkeypatch.setattr(JPEGLSLosslessDecoder, "_available", {})
    stack_from_testfile("MR_small_jpeg_ls_lossless.dcm", tmp_path)
    with pytest.raises(DicomError, match=r"slice0: cannot decode .*JPEG-LS Lossless.*pip install"):
        read_series(tmp_path)


def test_pydicom_truncated_pixel_data(tmp_path):
    stack_from_testfile("MR_truncated.dcm", tmp_path)
    with pytest.raises(DicomError, match=r"slice0: PixelData \(7FE0,0010\) holds 8130 bytes"):
        read_series(tmp_path)


# ------------------------------------------------------------------------------ rejected input


def test_empty_folder(tmp_path):
    with pytest.raises(DicomError, match="folder is empty"):
        read_series(tmp_path)


def test_missing_path(tmp_path):
    with pytest.raises(DicomError, match="no such file or folder"):
        read_series(tmp_path / "nope")


def test_folder_without_dicom(tmp_path):
    (tmp_path / "a.txt").write_text("hello")
    with pytest.raises(DicomError, match="no MR image series among 1 file"):
        read_series(tmp_path)


def test_no_mr_series(tmp_path, series_dir):
    for f in series_dir[1]:

        def to_ct(ds):
            ds.Modality = "CT"
            ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = pydicom.uid.CTImageStorage

        edit(f, to_ct)
    with pytest.raises(DicomError, match=r"no MR image series.*non-MR series: \['CT'\]"):
        read_series(series_dir[0])


@pytest.mark.parametrize(
    ("tag", "code"),
    [
        ("ImagePositionPatient", r"\(0020,0032\)"),
        ("ImageOrientationPatient", r"\(0020,0037\)"),
        ("PixelSpacing", r"\(0028,0030\)"),
    ],
)
def test_missing_geometry_tag(series_dir, tag, code):
    files = series_dir[1]
    edit(files[3], lambda ds: delattr(ds, tag))
    with pytest.raises(DicomError, match=rf"IM_0003\.dcm: missing {tag} {code}"):
        read_series(series_dir[0])


def test_missing_series_uid(series_dir):
    edit(series_dir[1][0], lambda ds: delattr(ds, "SeriesInstanceUID"))
    with pytest.raises(
        DicomError, match=r"IM_0000\.dcm: MR image without SeriesInstanceUID \(0020,000E\)"
    ):
        read_series(series_dir[0])


def test_non_orthonormal_orientation(series_dir):
    edit(series_dir[1][1], lambda ds: setattr(ds, "ImageOrientationPatient", [1, 0, 0, 1, 0, 0]))
    with pytest.raises(
        DicomError,
        match=r"IM_0001\.dcm: ImageOrientationPatient.*orthonormal.*got \[1\.0, 0\.0, 0\.0, 1\.0, "
        r"0\.0, 0\.0\] \(",
    ) as info:
        read_series(series_dir[0])
    assert "np.float64" not in str(info.value)


def test_bad_pixel_spacing_message_has_plain_numbers(series_dir):
    edit(series_dir[1][0], lambda ds: setattr(ds, "PixelSpacing", [0.8, -1.0]))
    with pytest.raises(DicomError, match=r"PixelSpacing.*expected > 0 mm, got \[0\.8, -1\.0\]$"):
        read_series(series_dir[0])


def test_mixed_orientations(series_dir):
    edit(series_dir[1][4], lambda ds: setattr(ds, "ImageOrientationPatient", [1, 0, 0, 0, 1, 0]))
    with pytest.raises(DicomError, match=r"mixed orientations: IM_0004\.dcm"):
        read_series(series_dir[0])


def test_mixed_matrix_size(tmp_path, rng):
    a = make_volume(rng.integers(0, 100, (3, 4, 5)), (1.0, 1.0, 1.0))
    files = write_series(a, tmp_path)
    b = make_volume(rng.integers(0, 100, (1, 4, 6)), (1.0, 1.0, 1.0), origin_mm=(-40, 25, 15.5))
    uid = pydicom.dcmread(files[0]).SeriesInstanceUID
    write_series(b, tmp_path, series_uid=uid, filename_pattern="extra{index}")
    with pytest.raises(DicomError, match=r"Rows.*Columns.*4x6.*one matrix size"):
        read_series(tmp_path)


def test_mixed_pixel_spacing(series_dir):
    edit(series_dir[1][2], lambda ds: setattr(ds, "PixelSpacing", [0.8, 1.2]))
    with pytest.raises(DicomError, match=r"IM_0002\.dcm: PixelSpacing.*one pixel spacing"):
        read_series(series_dir[0])


def test_missing_slice_gap_is_located(series_dir):
    folder, files, _ = series_dir
    files[3].unlink()
    with pytest.raises(
        DicomError,
        match=r"unequal slice spacing: expected 2\.5000 mm.*got 5\.0000 mm between IM_0002\.dcm"
        r".* and IM_0004\.dcm.*1 missing slice\(s\) between positions",
    ):
        read_series(folder)


def test_uneven_spacing_beyond_tolerance(series_dir):
    folder, files, vol = series_dir
    shifted = vol.pcs_from_index([2, 0, 0]) + 0.05 * vol.pcs_from_dcs[:3, 0]
    edit(files[2], lambda ds: setattr(ds, "ImagePositionPatient", [f"{x:.6f}" for x in shifted]))
    with pytest.raises(DicomError, match=r"unequal slice spacing.*2\.5500 mm between IM_0001"):
        read_series(folder)


def test_spacing_within_tolerance_is_accepted(series_dir):
    folder, files, vol = series_dir
    shifted = vol.pcs_from_index([2, 0, 0]) + 0.004 * vol.pcs_from_dcs[:3, 0]
    edit(files[2], lambda ds: setattr(ds, "ImagePositionPatient", [f"{x:.6f}" for x in shifted]))
    assert read_series(folder).spacing_mm[0] == pytest.approx(2.5, abs=0.01)


def test_duplicate_positions(series_dir, tmp_path):
    folder, files, _ = series_dir
    dup = folder / "dup.dcm"
    shutil.copy(files[1], dup)
    edit(dup, lambda ds: setattr(ds, "SOPInstanceUID", pydicom.uid.generate_uid()))
    with pytest.raises(DicomError, match=r"have the same ImagePositionPatient.*multi-echo"):
        read_series(folder)


def test_sheared_stack(series_dir):
    folder, files, vol = series_dir
    moved = vol.pcs_from_index([4, 0, 0]) + 0.5 * vol.pcs_from_dcs[:3, 2]  # along the row
    edit(files[4], lambda ds: setattr(ds, "ImagePositionPatient", [f"{x:.6f}" for x in moved]))
    with pytest.raises(
        DicomError, match=r"IM_0004\.dcm: ImagePositionPatient \(0020,0032\) is 0\.500 mm off"
    ):
        read_series(folder)


def test_truncated_pixel_data_of_generated_file(series_dir):
    folder, files, _ = series_dir
    data = files[2].read_bytes()
    files[2].write_bytes(data[:-40])
    with pytest.raises(DicomError, match=r"IM_0002\.dcm: .*truncated"):
        read_series(folder)


def test_truncated_header(series_dir):
    folder, files, _ = series_dir
    files[5].write_bytes(files[5].read_bytes()[:300])  # the last slice: no gap would show it
    with pytest.raises(DicomError, match=r"IM_0005\.dcm: MR image without .*truncated"):
        read_series(folder)


def test_truncated_file_meta(series_dir):
    folder, files, _ = series_dir
    files[0].write_bytes(files[0].read_bytes()[:150])
    with pytest.raises(DicomError, match=r"IM_0000\.dcm: .*MediaStorageSOPClassUID.*truncated"):
        read_series(folder)


def test_cut_inside_an_element(series_dir):
    folder, files, _ = series_dir
    data = files[1].read_bytes()
    files[1].write_bytes(data[: len(data) - int(np.prod(series_dir[2].shape[1:])) * 2 - 3])
    with pytest.raises(DicomError, match=r"IM_0001\.dcm: .*truncated"):
        read_series(folder)


def test_missing_pixel_data(series_dir):
    folder, files, _ = series_dir
    edit(files[0], lambda ds: delattr(ds, "PixelData"))
    with pytest.raises(DicomError, match=r"IM_0000\.dcm: no PixelData \(7FE0,0010\)"):
        read_series(folder)


def test_write_rejects_non_finite(tmp_path, integer_volume):
    vox = integer_volume.voxels.copy()
    vox[0, 0, 0] = np.nan
    bad = Volume(vox, integer_volume.spacing_mm, integer_volume.pcs_from_dcs)
    with pytest.raises(DicomError, match="NaN or inf"):
        write_series(bad, tmp_path)


def test_write_rejects_sheared_geometry(tmp_path, integer_volume):
    m = integer_volume.pcs_from_dcs.copy()
    m[0, 1] = 0.3
    bad = Volume(integer_volume.voxels, integer_volume.spacing_mm, m)
    with pytest.raises(DicomError, match="orthonormal columns"):
        write_series(bad, tmp_path)


def test_write_enhanced_rejects_bad_frame_order(tmp_path, integer_volume):
    with pytest.raises(DicomError, match="frame_order must permute"):
        write_enhanced(integer_volume, tmp_path / "e.dcm", frame_order=[0, 0, 1, 2, 3])


def test_truncated_compressed_pixel_data(tmp_path):
    files = stack_from_testfile("MR_small_RLE.dcm", tmp_path)
    files[1].write_bytes(files[1].read_bytes()[:-2000])
    with pytest.raises(DicomError, match=r"slice1: .*(truncated|cannot decode)"):
        read_series(tmp_path)


def test_empty_file_list():
    with pytest.raises(DicomError, match="no files given"):
        read_series([])


def test_same_uids_give_identical_files(tmp_path, oblique_volume):
    a = write_series(oblique_volume, tmp_path / "a", series_uid="1.2.826.0.1.3680043.9.7.1")
    b = write_series(oblique_volume, tmp_path / "b", series_uid="1.2.826.0.1.3680043.9.7.1")
    assert [f.read_bytes() for f in a] == [f.read_bytes() for f in b]
    sops = {pydicom.dcmread(f).SOPInstanceUID for f in a}
    assert len(sops) == len(a)


# ------------------------------------------------------------------------------ reproducible files


def test_write_series_twice_gives_byte_identical_files(tmp_path, oblique_volume):
    """UIDs, dates and pixel scaling derive from the volume: the same volume, the same bytes."""
    a = write_series(oblique_volume, tmp_path / "a")
    b = write_series(oblique_volume, tmp_path / "b")
    assert [f.name for f in a] == [f.name for f in b]
    for fa, fb in zip(a, b, strict=True):
        assert fa.read_bytes() == fb.read_bytes(), fa.name


def test_write_enhanced_twice_gives_byte_identical_files(tmp_path, oblique_volume):
    a = write_enhanced(oblique_volume, tmp_path / "a.dcm", per_frame_geometry=True)
    b = write_enhanced(oblique_volume, tmp_path / "b.dcm", per_frame_geometry=True)
    assert a.read_bytes() == b.read_bytes()


def test_written_uids_follow_the_content(tmp_path, oblique_volume):
    """Reproducible, not constant: a different volume gets different UIDs."""
    other = Volume(
        oblique_volume.voxels + 1.0, oblique_volume.spacing_mm, oblique_volume.pcs_from_dcs
    )
    uids = []
    for n, vol in enumerate((oblique_volume, other)):
        ds = pydicom.dcmread(write_enhanced(vol, tmp_path / f"e{n}.dcm"))
        first = pydicom.dcmread(write_series(vol, tmp_path / f"s{n}")[0])
        uids.append((ds.SOPInstanceUID, ds.SeriesInstanceUID, first.SOPInstanceUID))
    assert all(x != y for x, y in zip(*uids, strict=True))
