"""The twin's real-time frames: tissue, the needle's void only in tissue, bloom, offset, noise,
timestamps."""

import numpy as np
import pytest

from sunram_lab import frames
from sunram_lab.errors import FeedbackError
from sunram_lab.feedback import plane_through_needle
from sunram_lab.world.realtime import (
    Needle,
    NeedleArtefact,
    RealtimeSequence,
    RealtimeSettings,
    render_frame,
    render_frames,
    tissue_entry_rbf,
)
from sunram_lab.world.scans import nominal_pcs_from_rbf
from sunram_lab.world.scene import default_scene, intensity_rbf

PCS_FROM_RBF = nominal_pcs_from_rbf()
RBF_FROM_PCS = frames.invert(PCS_FROM_RBF)
SCENE = default_scene()
TIP = np.array([10.0, 100.0, 40.0])
D = np.array([0.0, 1.0, 0.0])


def _plane(tip=TIP, d=D, **kw):
    return plane_through_needle(
        frames.apply(PCS_FROM_RBF, tip), frames.apply_direction(PCS_FROM_RBF, d), **kw
    )


def test_clean_frame_is_the_scene_without_a_needle():
    plane = _plane()
    f = render_frame(
        SCENE,
        plane,
        RBF_FROM_PCS,
        None,
        np.random.default_rng(0),
        RealtimeSettings(snr=None, psf_sigma_px=0.0),
    )
    rc = np.array([[127, 127], [10, 10], [127, 100]])
    expected = intensity_rbf(SCENE, plane.rbf_from_pixel(rc, RBF_FROM_PCS))
    np.testing.assert_allclose(f.pixels[rc[:, 0], rc[:, 1]], expected, atol=1e-6)


def test_void_in_tissue_and_bloom_at_the_tip():
    plane = _plane()
    art = NeedleArtefact(void_radius_mm=1.5, bloom_radius_mm=3.0, void_signal=0.0)
    s = RealtimeSettings(snr=None, psf_sigma_px=0.0, artefact=art)
    rng = np.random.default_rng(0)
    f = render_frame(SCENE, plane, RBF_FROM_PCS, Needle.straight(TIP, D), rng, s)
    empty = render_frame(SCENE, plane, RBF_FROM_PCS, None, rng, s)
    r, c = np.round(f.truth.tip_px).astype(int)
    dc = int(round(10 / plane.pixel_spacing_mm[1]))
    # shaft 10 mm behind the tip: slab of 5 mm, chord 3 mm -> 60 % dark
    assert f.pixels[r, c - dc] == pytest.approx(0.4 * empty.pixels[r, c - dc], abs=0.05)
    # tip: the 6 mm ball fills the 5 mm slab
    assert f.pixels[r, c] == pytest.approx(0.0, abs=1e-6)
    # 2.5 mm off the axis beside the shaft: untouched; at the tip: inside the bloom
    off = int(round(2.5 / plane.pixel_spacing_mm[0]))
    assert f.pixels[r + off, c - dc] == pytest.approx(empty.pixels[r + off, c - dc])
    assert f.pixels[r + off, c] < 0.9 * empty.pixels[r + off, c]
    # in air (before the entry) nothing changes: the needle is invisible there
    entry_col = int(np.floor(f.truth.entry_px[1])) - 3
    np.testing.assert_array_equal(f.pixels[:, :entry_col], empty.pixels[:, :entry_col])


def test_truth_entry_and_tip():
    needle = Needle.straight(TIP, D)
    entry = tissue_entry_rbf(SCENE, needle)
    assert intensity_rbf(SCENE, entry + 0.1 * D) > 0 and intensity_rbf(SCENE, entry - 0.1 * D) == 0
    assert tissue_entry_rbf(SCENE, Needle.straight([0.0, 30.0, 40.0], D)) is None


def test_artefact_offset_moves_the_void_not_the_truth():
    plane = _plane()
    base = RealtimeSettings(snr=None, psf_sigma_px=0.0)
    shifted = RealtimeSettings(
        snr=None, psf_sigma_px=0.0, artefact=NeedleArtefact(offset_mm=(0.0, 3.0))
    )
    rng = np.random.default_rng(0)
    a = render_frame(SCENE, plane, RBF_FROM_PCS, Needle.straight(TIP, D), rng, base)
    b = render_frame(SCENE, plane, RBF_FROM_PCS, Needle.straight(TIP, D), rng, shifted)
    np.testing.assert_allclose(a.truth.tip_px, b.truth.tip_px)
    col = int(round(a.truth.tip_px[1])) - 10
    rows_a = np.argmin(a.pixels[100:156, col]) + 100
    rows_b = np.argmin(b.pixels[100:156, col]) + 100
    assert (rows_b - rows_a) * plane.pixel_spacing_mm[0] == pytest.approx(3.0, abs=1.2)


def test_noise_level_matches_the_snr():
    plane = _plane()
    f = render_frame(
        SCENE, plane, RBF_FROM_PCS, None, np.random.default_rng(1), RealtimeSettings(snr=10.0)
    )
    air = f.pixels[:40, :40]  # Rayleigh in air: mean σ·sqrt(π/2)
    assert air.mean() == pytest.approx(0.1 * np.sqrt(np.pi / 2), rel=0.05)


def test_timestamps_interval_and_latency():
    seq = RealtimeSequence(frame_interval_s=0.05)
    acq, dlv = seq.timestamps(200, np.random.default_rng(2))
    np.testing.assert_allclose(np.diff(acq), 0.05)
    lat = dlv - acq
    assert lat.min() >= 0.15 and lat.max() <= 0.35 + 0.05 * 5
    assert np.all(np.diff(dlv) >= 0)
    with pytest.raises(FeedbackError):
        RealtimeSequence(latency_min_s=0.4, latency_max_s=0.3)
    planes = [_plane(), _plane()]
    out = render_frames(
        SCENE,
        planes,
        RBF_FROM_PCS,
        [None, None],
        np.random.default_rng(3),
        RealtimeSettings(sequence=seq),
    )
    assert out[1].acquired_s == pytest.approx(0.05)
    assert 0.15 <= out[0].delivered_s - out[0].acquired_s <= 0.35


def test_needle_validation():
    with pytest.raises(FeedbackError, match="needle points"):
        Needle(np.zeros((1, 3)))


@pytest.mark.parametrize(
    "d, prefer, kw",
    [
        (D, "sagittal", {}),  # the needle in the slice
        ([0.3, 0.9, 0.3], "sagittal", {"thickness_mm": 2.0}),  # oblique, partly out of it
        ([0.0, 0.0, 1.0], "sagittal", {}),  # along the slice's normal: a disc
        ([0.2, 0.95, -0.1], "coronal", {"thickness_mm": 0.0}),
        ([0.6, 0.6, 0.5], "axial", {}),
    ],
)
def test_void_near_the_needle_only_is_the_void_over_the_whole_box(monkeypatch, d, prefer, kw):
    """render_frame evaluates each needle segment (and the bloom) only on the pixels near its
    projection and skips segments far off the slab: value for value the fractions over the whole
    bounding box (the speed-up changes no pixel)."""
    import sunram_lab.world.realtime as realtime

    full = realtime._void_fraction
    seen = []

    def both(points, normal, needle_pcs, art, thickness, *, grid=None):
        near = full(points, normal, needle_pcs, art, thickness, grid=grid)
        np.testing.assert_array_equal(near, full(points, normal, needle_pcs, art, thickness))
        seen.append(grid is not None and np.count_nonzero(near))
        return near

    monkeypatch.setattr(realtime, "_void_fraction", both)
    d = np.asarray(d, float) / np.linalg.norm(d)
    s_mm = np.linspace(150.0, 0.0, 61)[:, None]  # 60 segments, bending by up to 4.5 mm
    bent = Needle(TIP - s_mm * d + 2e-4 * (150.0 - s_mm) ** 2 * np.array([0.0, 0.0, 1.0]) * 0.5
                  - 2e-4 * 150.0**2 * np.array([0.0, 0.0, 0.5]))  # fmt: skip
    for art in (NeedleArtefact(), NeedleArtefact(bloom_radius_mm=0.0),
                NeedleArtefact(bloom_offset_mm=(1.0, 1.5), offset_mm=(0.7, -0.4))):  # fmt: skip
        s = RealtimeSettings(snr=None, artefact=art)
        for needle in (Needle.straight(TIP, d), bent):
            plane = _plane(TIP + [1.0, 0.0, 0.5], D, prefer=prefer, **kw)
            render_frame(SCENE, plane, RBF_FROM_PCS, needle, np.random.default_rng(0), s)
    assert len(seen) == 6 and all(seen)


@pytest.mark.parametrize("prefer", ["sagittal", "axial", "coronal"])
def test_the_frames_pixels_axis_by_axis_are_the_pixel_grid(prefer):
    """render_frame makes the frame's points axis by axis (no (n, 3) array): the same points
    and the same tissue signal, value for value."""
    import sunram_lab.world.realtime as realtime
    from sunram_lab.world.scene import intensity_xyz

    plane = _plane(TIP, np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3]), prefer=prefer)
    rows, cols = plane.shape
    m = RBF_FROM_PCS @ plane.pcs_from_ics
    grid = realtime._pixel_grid(m, plane, (0, 0), (rows, cols))
    axes = realtime._pixel_axes(m, plane, rows, cols)
    for a in range(3):
        np.testing.assert_array_equal(axes[a], grid[..., a].reshape(-1))
    np.testing.assert_array_equal(
        intensity_xyz(SCENE, axes).reshape(rows, cols), intensity_rbf(SCENE, grid)
    )
