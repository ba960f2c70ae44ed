"""Reachable workspace of the shipped machine against the paper's stated ranges."""

import numpy as np
import pytest

from hkmu import paper
from hkmu.geometry.workspace import orientation_slice, scan_workspace, serial_corners

RANGE_TOLERANCE = 0.10  # the acceptance: within 10 % of the paper's ranges


@pytest.fixture(scope="module")
def scan(machine):
    return scan_workspace(machine, step_deg=2.0, step_m=0.02)


@pytest.mark.parametrize("key", list(paper.WORKSPACE_RANGES))
def test_ranges_within_ten_percent_of_paper(scan, key):
    lo, hi = scan.ranges[key]
    plo, phi = paper.WORKSPACE_RANGES[key]
    assert lo == pytest.approx(plo, rel=RANGE_TOLERANCE), (key, lo, plo)
    assert hi == pytest.approx(phi, rel=RANGE_TOLERANCE), (key, hi, phi)
    assert not scan.at_grid_edge


def test_z_range_is_the_stroke_range(scan, machine):
    """z0 spans exactly the slider stroke at the home orientation: [0.85 - l_p - L, 0.85 - L]."""
    dims = machine.reference_dimensions()
    a, H = dims["a"], dims["r_a"] - dims["r_b"]
    L = np.sqrt(a**2 - H**2)
    lo, hi = machine.limbs[0].stroke
    h = machine.base_height
    assert scan.ranges["z_m"][1] == pytest.approx(h - lo - L, abs=1e-6)
    assert scan.ranges["z_m"][0] == pytest.approx(h - hi - L, abs=1e-6)


def test_workspace_symmetric_about_psi_zero(scan):
    assert scan.psi[0] == pytest.approx(-scan.psi[-1])
    np.testing.assert_array_equal(scan.reachable, scan.reachable[::-1, :, :])
    assert scan.ranges["psi_deg"][0] == pytest.approx(-scan.ranges["psi_deg"][1], abs=1e-9)


def test_workspace_symmetric_about_x_zero(scan, machine):
    assert scan.ranges["x_m"][0] == pytest.approx(-scan.ranges["x_m"][1], abs=1e-12)
    assert np.abs(scan.parasitic_xy[..., 0]).max() < 1e-15  # Eq A5: x = 0
    corners = serial_corners(machine)
    assert corners[:, 0].min() == pytest.approx(-corners[:, 0].max())


def test_orientation_slice_mirror(machine):
    psi, theta, ok = orientation_slice(machine, 0.25, step_deg=2.0)
    np.testing.assert_array_equal(ok, ok[::-1, :])
    assert ok[np.argmin(np.abs(psi)), np.argmin(np.abs(theta))]


def test_the_scan_does_not_depend_on_its_batches_or_threads(machine):
    """Two threads over batches of 700 poses against one pass: the same grid bit for bit; the progress
    counts every pose once, in increasing order."""
    kw = dict(step_deg=4.0, step_m=0.05, refine=False)
    calls = []
    one = scan_workspace(machine, chunk=10**6, workers=1, **kw)
    split = scan_workspace(machine, chunk=700, workers=2, progress=lambda done, n: calls.append((done, n)), **kw)
    for name in ("reachable", "reasons", "parasitic_xy"):
        assert np.array_equal(getattr(one, name), getattr(split, name), equal_nan=True)
    n = one.reachable.size
    assert len(calls) == -(-n // 700) and [c[0] for c in calls] == sorted(c[0] for c in calls) and calls[-1] == (n, n)
    assert one.ranges == split.ranges


@pytest.mark.parametrize("name", ["hkmu_2pru_prs_xy", "tricept_xy"])
def test_the_pruned_bisection_gives_the_extremes_of_halving_every_candidate(name):
    """Dropping the candidates that cannot beat their extreme's best changes no extreme, bit for bit."""
    from hkmu.geometry.machine_file import load_machine
    from hkmu.geometry.workspace import _bisect_extremes, _parallel_reachable

    m = load_machine(name)
    scan = scan_workspace(m, step_deg=6.0, step_m=0.06, refine=False)
    grids = (scan.psi, scan.theta, scan.z0)
    idx = np.argwhere(scan.reachable)
    extremes = []
    for axis in range(3):
        for sign in (-1, 1):
            k = idx[:, axis].min() if sign < 0 else idx[:, axis].max()
            sel = idx[idx[:, axis] == k]
            extremes.append((np.stack([grids[a][sel[:, a]] for a in range(3)], axis=-1), axis,
                             sign * (grids[axis][1] - grids[axis][0])))
    expected = []
    for start, axis, step in extremes:  # every candidate halved 30 times
        lo, hi = np.zeros(len(start)), np.ones(len(start))
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            pts = start.copy()
            pts[:, axis] += mid * step
            ok = _parallel_reachable(m, pts[:, 0], pts[:, 1], pts[:, 2])[0]
            lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        reached = start[:, axis] + lo * step
        expected.append(float(reached.max() if step > 0 else reached.min()))
    assert _bisect_extremes(m, extremes) == expected
    assert sum(len(s) for s, _, _ in extremes) > len(extremes)  # extremes of several candidates
