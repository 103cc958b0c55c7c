import math

import numpy as np
import pytest

from rockpipe.dem import geometry


@pytest.mark.parametrize("aspect", [1.0, 1.7, 2.5, 4.0])
def test_clump_area_is_that_of_the_equivalent_disc(aspect):
    discs, area = geometry.clump_discs(0.3, aspect)
    assert area == pytest.approx(math.pi * 0.09)
    # independent check by rasterising the union of the discs
    raster = geometry.area_fraction(discs[:, 0], discs[:, 1], discs[:, 2], (-1, 1, -1, 1), 0.002) * 4
    assert raster == pytest.approx(area, rel=5e-3)
    length = np.ptp(discs[:, 0]) + 2 * discs[0, 2]
    assert length / (2 * discs[0, 2]) == pytest.approx(aspect, rel=1e-9)


def test_porosity_of_one_disc_in_a_square():
    phi = geometry.porosity_2d([0.5], [0.5], [0.4], (0, 1, 0, 1), 0.001)
    assert phi == pytest.approx(1 - math.pi * 0.16, abs=2e-4)


def test_surface_height_takes_the_highest_grain():
    x = np.array([0.0, 1.0])
    y = np.array([0.0, 0.5])
    r = np.array([1.0, 0.3])
    assert geometry.surface_height(1.0, x, y, r) == pytest.approx(0.8)
    assert geometry.surface_height(0.0, x, y, r) == pytest.approx(1.0)
    assert geometry.surface_height(5.0, x, y, r) == -math.inf


def test_first_contact_distance_against_inflated_circle():
    t = geometry.first_contact_distance((0.0, 5.0), (0.0, -1.0), [0.0], [0.0], [1.0], 0.5)
    assert t == pytest.approx(3.5)
    miss = geometry.first_contact_distance((3.0, 5.0), (0.0, -1.0), [0.0], [0.0], [1.0], 0.5)
    assert miss == math.inf


def test_plate_inertia_of_a_disc_and_of_a_clump():
    m, (cx, cy), i = geometry.plate_inertia([0.2], [-0.1], [0.3], 2650.0, cells=800)
    assert m == pytest.approx(2650.0 * math.pi * 0.09, rel=1e-3)
    assert (cx, cy) == pytest.approx((0.2, -0.1), abs=1e-6)
    assert i[2] == pytest.approx(0.5 * m * 0.09, rel=2e-3)  # a disc: m r^2 / 2
    assert i[0] == pytest.approx(0.25 * m * 0.09 + m / 12.0, rel=2e-3)  # slab of unit thickness
    discs, area = geometry.clump_discs(0.3, 3.0)
    coarse = geometry.plate_inertia(discs[:, 0], discs[:, 1], discs[:, 2], 2650.0, cells=400)
    fine = geometry.plate_inertia(discs[:, 0], discs[:, 1], discs[:, 2], 2650.0, cells=1600)
    assert coarse[0] == pytest.approx(2650.0 * area, rel=1e-3)
    assert coarse[2][2] == pytest.approx(fine[2][2], rel=1e-3)
    # what LAMMPS would use without the infile: 2/5 m r^2 per sphere plus m d^2
    each = 2650.0 * area / len(discs)
    spheres = sum(0.4 * each * r * r + each * x * x for x, _, r in discs)
    assert coarse[2][2] > 1.2 * spheres
    # a clump lying along y has its long-axis moment in Ixx, not Iyy
    rotated = geometry.plate_inertia(discs[:, 1], discs[:, 0], discs[:, 2], 2650.0, cells=400)
    assert rotated[2][0] == pytest.approx(coarse[2][1], rel=1e-9)
