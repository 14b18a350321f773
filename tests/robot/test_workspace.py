"""Workspace maps (II-B.3): the numbers of III-1 and the VoxelGrid object."""

import dataclasses

import numpy as np
import pytest

from sunram_lab import figures, thesis
from sunram_lab.robot import SUNRAM7, forward, inverse_batch
from sunram_lab.robot.workspace import (
    VoxelGrid,
    WorkspaceSettings,
    cone_directions,
    ik_quality_map,
    monte_carlo_map,
)
from sunram_lab.studies.workspace import (
    WorkspaceStudySettings,
    grid_origin_readings,
    ik_cone_readings,
    share_in_box,
)


@pytest.fixture(scope="module")
def mc():
    return monte_carlo_map(np.random.default_rng(7))


def test_centre_region_share_and_voxel_count(mc):
    grid, tips = mc
    share = 100 * share_in_box(tips)
    # binomial sd of a share of 0.178 over 1e5 samples: 0.12 percentage points
    assert abs(share - thesis.value("workspace_centre_share")) < 4 * 0.121
    # voxel count over seeds varies by ~15: the thesis's 5,100 lies within
    assert abs(len(grid) - thesis.value("workspace_voxels")) < 60
    assert grid.volume_l == pytest.approx(len(grid) / 1000)


def test_quality_is_normalised_std(mc):
    grid, _ = mc
    assert grid.quality.max() == pytest.approx(1.0)
    assert np.all(grid.quality >= 0)
    assert grid.counts.sum() == 100_000


def _hand_monte_carlo(seed, settings):
    """eq. 10 by hand, one voxel at a time: the same draws as ``monte_carlo_map``, each
    voxel's directions averaged, normalised, the angles to that mean taken with ``arccos``
    and their standard deviation with ``np.std``; then divided by the largest (III-1)."""
    q = np.random.default_rng(seed).uniform(SUNRAM7.lower, SUNRAM7.upper, (settings.n_samples, 5))
    tips, dirs = forward(q)
    keys = [tuple(k) for k in np.floor(tips / settings.voxel_mm).astype(int).tolist()]
    std = {}
    for key in set(keys):
        d = dirs[[k == key for k in keys]]
        mean = d.sum(axis=0) / np.linalg.norm(d.sum(axis=0))
        std[key] = float(np.std(np.arccos(np.clip(d @ mean, -1.0, 1.0))))
    top = max(std.values())
    return {k: v / top for k, v in std.items()}, {k: keys.count(k) for k in std}


@pytest.mark.parametrize("voxel_mm", [10.0, 40.0])
def test_monte_carlo_quality_is_eq_10_by_hand(voxel_mm):
    settings = WorkspaceSettings(n_samples=3000, voxel_mm=voxel_mm)
    grid, _ = monte_carlo_map(np.random.default_rng(5), settings)
    quality, counts = _hand_monte_carlo(5, settings)
    assert len(grid) == len(quality)
    got = {
        tuple(k): (float(v), int(c))
        for k, v, c in zip(grid.indices.tolist(), grid.quality, grid.counts, strict=True)
    }
    assert sum(c > 2 for c in counts.values()) > 20  # voxels with a spread to measure
    for key, value in quality.items():
        assert got[key][1] == counts[key]
        assert got[key][0] == pytest.approx(value, abs=1e-9), key


def test_monte_carlo_quality_is_zero_where_no_voxel_spreads():
    """Voxels of 1 µm: every voxel holds one sample, so every spread is 0 and the III-1
    normalisation would be 0/0; the map defines the quality as 0 there."""
    grid, _ = monte_carlo_map(
        np.random.default_rng(1), WorkspaceSettings(n_samples=200, voxel_mm=1e-3)
    )
    assert len(grid) == 200 and np.all(grid.counts == 1)
    np.testing.assert_array_equal(grid.quality, np.zeros(200))


def test_voxel_grid_refuses_a_nan_quality():
    with pytest.raises(ValueError, match="quality: expected 2 finite values.*1 NaN"):
        VoxelGrid(np.zeros(3), 10.0, np.zeros((2, 3), int), np.array([0.5, np.nan]), np.ones(2))


def test_cone_directions_spread_in_cone():
    d = cone_directions(100, np.pi / 4)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    angles = np.arccos(d[:, 1])
    assert angles.max() <= np.pi / 4 + 1e-12
    # evenly spread: nearest-neighbour angles vary little
    cos = d @ d.T
    np.fill_diagonal(cos, -1)
    nn = np.arccos(cos.max(axis=1))
    assert nn.std() / nn.mean() < 0.25


def test_ik_map_counts_reachable_directions(mc):
    grid, _ = mc
    sub = dataclasses.replace(
        grid, indices=grid.indices[:50], quality=grid.quality[:50], counts=grid.counts[:50]
    )
    settings = WorkspaceSettings(ik_normalisation="n_directions")
    ik = ik_quality_map(sub, settings)
    dirs = cone_directions(100, np.pi / 4)
    for n in range(0, 50, 7):
        reach = inverse_batch(np.broadcast_to(sub.centres_mm[n], (100, 3)), dirs, SUNRAM7)
        assert ik.counts[n] == reach.reachable.sum()
        assert ik.quality[n] == pytest.approx(reach.reachable.mean())


def test_voxel_grid_mask_lookup_and_save(mc, tmp_path):
    grid, _ = mc
    masked = grid.mask(0.4)
    assert len(masked) == int(np.sum(grid.quality >= 0.4)) and 0 < len(masked) < len(grid)
    assert np.all(masked.quality >= 0.4)
    centres = masked.centres_mm[:5]
    assert masked.contains(centres).all()
    assert not masked.contains([[1000.0, 0, 0]]).any()
    np.testing.assert_allclose(grid.quality_at(centres), masked.quality[:5])
    back = VoxelGrid.load(grid.save(tmp_path / "mc.npz"))
    np.testing.assert_array_equal(back.indices, grid.indices)
    np.testing.assert_allclose(back.quality, grid.quality)


def test_voxel_grid_plots_opaque_above_threshold(mc):
    import matplotlib

    matplotlib.use("Agg")
    grid, _ = mc
    fig = figures.workspace_scatter(grid, 0.4)
    ax = fig.axes[0]
    faint, opaque = ax.collections[0], ax.collections[1]
    assert len(opaque.get_offsets()) == int((grid.quality >= 0.4).sum())
    assert len(faint.get_offsets()) == int((grid.quality < 0.4).sum())
    assert opaque.get_alpha() > faint.get_alpha()


def test_settings_reject_unknown_readings():
    with pytest.raises(ValueError, match="grid_origin"):
        WorkspaceSettings(grid_origin="centre")
    with pytest.raises(ValueError, match="ik_normalisation"):
        WorkspaceSettings(ik_normalisation="sum")


def test_grid_origin_readings_rows():
    table = grid_origin_readings(
        [3], WorkspaceStudySettings(maps=WorkspaceSettings(n_samples=5000))
    )
    assert table["grid_origin"].tolist() == ["rbf", "samples"]
    assert (table["voxels"] > 0).all()


def test_ik_cone_readings_keep_every_reading(mc):
    grid, _ = mc
    sub = dataclasses.replace(
        grid, indices=grid.indices[::40], quality=grid.quality[::40], counts=grid.counts[::40]
    )
    table, maps = ik_cone_readings(sub)
    assert len(table) == 4 and set(maps) == {
        (45.0, "max"),
        (45.0, "n_directions"),
        (90.0, "max"),
        (90.0, "n_directions"),
    }
    # the share out of 100 and out of the best voxel rank the voxels alike
    a, b = maps[(45.0, "max")], maps[(45.0, "n_directions")]
    np.testing.assert_array_equal(a.counts, b.counts)
    assert a.quality.max() == pytest.approx(1.0)
    # a narrower cone is reachable from at least as many voxels as a hemisphere
    assert (
        table.iloc[0]["voxels reachable from any direction"]
        >= table.iloc[2]["voxels reachable from any direction"]
    )


def test_vectorised_lookup_matches_a_dictionary_of_voxels(mc):
    """contains / quality_at (ravel_multi_index + searchsorted) against a plain dict lookup."""
    grid, _ = mc
    rng = np.random.default_rng(11)
    points = np.concatenate([rng.uniform(-150, 250, (5000, 3)), grid.centres_mm[:500]])
    table = {tuple(ix): n for n, ix in enumerate(grid.indices.tolist())}
    flat = [tuple(ix) for ix in grid.index_of(points).tolist()]
    expected_in = np.array([ix in table for ix in flat])
    expected_q = np.array([grid.quality[table[ix]] if ix in table else 0.0 for ix in flat])
    assert expected_in.sum() > 500
    np.testing.assert_array_equal(grid.contains(points), expected_in)
    np.testing.assert_array_equal(grid.quality_at(points), expected_q)
    assert grid.contains(points.reshape(10, -1, 3)).shape == (10, len(points) // 10)


def test_workspace_figure_has_equal_axis_scaling(mc):
    """Fig. 9/10 are drawn to scale: box sides in the ratio of the axis ranges shown."""
    grid, _ = mc
    fig = figures.workspace_scatter(grid, 0.4)
    ax = fig.axes[0]
    ranges = np.array([np.ptp(ax.get_xlim3d()), np.ptp(ax.get_ylim3d()), np.ptp(ax.get_zlim3d())])
    box = np.asarray(ax.get_box_aspect())
    np.testing.assert_allclose(box / box.max(), ranges / ranges.max(), rtol=1e-6)
    assert ax.get_xlabel() == "RBF x (mm)"
