"""PHANTOM's star setup rebuilt (fmmjax.phantom_lattice, scenes.neutron_star(lattice=
"closepacked")) against a real PHANTOM dump of it, and the stretch map's defining relation."""

from pathlib import Path

import numpy as np
import pytest

from fmmjax import scenes
from fmmjax.io.phantom import read_phantom
from fmmjax.phantom_lattice import (closepacked_sphere, phantom_star_positions,
                                    polytrope_table, stretch_map)

DUMP = Path(__file__).parent / "data" / "phantom" / "ns1002_00000"


def test_positions_are_phantoms_own():
    """PHANTOM v2026.0.1 set up this star (np = 1000 requested, R = 10 km, gamma = 2): the
    rebuilt setup gives its 1002 particles in its order, to the stretch map's tolerance."""
    dump = read_phantom(DUMP)
    pos, h = phantom_star_positions(1000, 2.0, 10.0)
    assert pos.shape == dump.positions.shape == (1002, 3)
    assert np.max(np.abs(pos - dump.positions)) < 1e-9 * 10.0
    star = scenes.neutron_star(1000, lattice="closepacked")
    np.testing.assert_array_equal(star.positions, pos)
    assert star.n == 1002 and star.meta["n_requested"] == 1000
    np.testing.assert_allclose(star.masses, 1.0 / 1002, rtol=1e-15)
    assert np.all(np.isfinite(star.h)) and np.all(star.h > 0)


def test_particle_count_never_below_the_request():
    """PHANTOM's rule: the fewest lattice particles not below the request (its N = 1e4 run of
    the star has 10659)."""
    r_tab, _ = polytrope_table(2.0, 10.0)
    assert len(closepacked_sphere(10000, r_tab[-1])[0]) == 10659
    for n in (1, 7, 100, 333):
        got = len(closepacked_sphere(n, 10.0)[0])
        assert got >= n


def test_stretch_map_puts_the_uniform_mass_fraction_at_the_new_radius():
    r_tab, rho_tab = polytrope_table(2.0, 10.0)
    assert len(r_tab) == 3142 and r_tab[-1] == pytest.approx(10.0, rel=1e-14)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (500, 3)) * 10.0
    pts = pts[np.linalg.norm(pts, axis=1) <= 10.0]
    new, _ = stretch_map(pts, np.ones(len(pts)), r_tab, rho_tab)
    mass_tab = np.concatenate([[0.0], np.cumsum(4 / 3 * np.pi * np.diff(r_tab**3)
                                                * rho_tab[1:])])
    frac_new = np.interp(np.linalg.norm(new, axis=1), r_tab, mass_tab) / mass_tab[-1]
    frac_old = (np.linalg.norm(pts, axis=1) / 10.0) ** 3
    assert np.max(np.abs(frac_new - frac_old)) < 1e-9
    # directions are kept
    cos = np.sum(new * pts, axis=1) / np.linalg.norm(new, axis=1) / np.linalg.norm(pts, axis=1)
    assert np.min(cos) > 1 - 1e-12


def test_unknown_lattice_is_an_error():
    with pytest.raises(ValueError, match="lattice"):
        scenes.neutron_star(100, lattice="cubic")
