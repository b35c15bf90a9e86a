"""A segment's drawn line computed over its window of the drive equals the
whole drive's computation (the tracker's stage one, lane_tracking)."""

import numpy as np
import pytest

from arcs.pipeline import lane_tracking as lt


def _whole_drive(sc_sh, s_mono, s_hit, oc, d, vlo, vhi, blo, bhi, a, b, lo_s, hi_s, ext_m, die_m):
    """The window as computed before: every array over the whole drive."""
    vp = np.interp(sc_sh, s_hit, oc) - d
    vis = (vp >= vlo) & (vp <= vhi) & ~((vp > blo) & (vp < bhi))
    i0, _, _ = lt._back_start(sc_sh, vis, a, die_m)
    if i0 < a:
        lo_s = min(lo_s, sc_sh[i0] - ext_m)
    w0 = min(i0, a, int(np.searchsorted(s_mono, lo_s, side="left")))
    w1 = max(b, int(np.searchsorted(s_mono, hi_s, side="right")))
    return w0, lo_s, vp[w0:w1]


@pytest.mark.parametrize("case", ["hidden-before", "seen-before", "jitter"])
def test_drawn_window_is_the_whole_drive_computation(case):
    rng = np.random.default_rng({"hidden-before": 1, "seen-before": 2, "jitter": 3}[case])
    n = 30000
    sc_sh = np.cumsum(rng.uniform(0.1, 0.6, n))
    if case == "jitter":             # a vehicle at standstill: chainage steps back a little
        sc_sh[5000:5050] -= np.linspace(0, 0.05, 50)
    s_mono = np.maximum.accumulate(sc_sh)
    d = 0.2 * np.sin(sc_sh / 50.0)
    vlo, vhi = np.full(n, -8.0), np.full(n, 8.0)
    blo, bhi = np.full(n, -1.4), np.full(n, 1.2)
    if case == "hidden-before":      # the line lay under the vehicle for 9000 sections before it
        blo[12000:21000] = -3.0
    a, b = 21000, 26000
    hits = np.sort(rng.choice(np.arange(a, b), 800, replace=False))
    s_hit = sc_sh[hits]
    if case == "jitter":
        s_hit = np.r_[sc_sh[5000:5050], s_hit]          # not increasing: the whole-drive path
    oc = -2.0 + 0.01 * rng.standard_normal(s_hit.size)
    args = (sc_sh, s_mono, s_hit, oc, d, vlo, vhi, blo, bhi, a, b, s_hit[0] - 12.0,
            s_hit[-1] + 12.0, 12.0, 40.0)
    w0, lo_s, vp = lt._drawn_window(*args, block=512)
    w0_r, lo_r, vp_r = _whole_drive(*args)
    assert (w0, lo_s) == (w0_r, lo_r)
    assert np.array_equal(vp, vp_r)
    if case == "hidden-before":      # the walk back crossed many blocks
        assert w0 < 12100
    if case == "seen-before":
        assert w0 > a - 400


def test_lines_per_row_is_the_sorted_table_without_its_empty_columns():
    """Many line windows over a drive, overlapping a few at a time, with
    gaps (NaN) inside them: every cross-section's lines, largest first,
    as sorting the (cross-sections x lines) table gives them."""
    rng = np.random.default_rng(8)
    n = 5000
    windows = []
    for _ in range(300):
        w0 = int(rng.integers(0, n - 10))
        vals = rng.uniform(-8, 8) + 0.01 * rng.standard_normal(int(rng.integers(2, min(400, n - w0))))
        vals[rng.random(vals.size) < 0.2] = np.nan
        windows.append((w0, vals))
    windows.append((100, np.full(50, 1.25)))            # two lines at the same place: a tie
    windows.append((120, np.full(50, 1.25)))
    table = np.full((n, len(windows)), np.nan)
    for k, (w0, vals) in enumerate(windows):
        table[w0:w0 + vals.size, k] = vals
    table = -np.sort(-table, axis=1)
    w = int(np.max(np.sum(np.isfinite(table), axis=1)))
    M = lt._lines_per_row(n, windows)
    assert M.shape == (n, w) and w < len(windows) // 10
    assert np.array_equal(M, table[:, :w], equal_nan=True)
    assert np.all(np.isnan(table[:, w:]))
    assert lt._lines_per_row(n, []).shape == (n, 1)
