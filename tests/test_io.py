"""fmmjax.io against a real PHANTOM run (tests/data/phantom, see its README): dumps read through
sarracen into Scenes, written back and read again; .ev files read and written in PHANTOM's
layout; ``python -m fmmjax compare`` on the real .ev and an fmmjax one."""
import math
from pathlib import Path

import jax
import numpy as np
import pytest
import sarracen

import fmmjax.io as fio
from fmmjax import sph
from fmmjax.__main__ import main as cli_main
from fmmjax.integrator import DIAGNOSTIC_NAMES
from fmmjax.io import ev as ev_module
from fmmjax.io import phantom as phantom_module
from fmmjax.lab import compare

jax.config.update("jax_enable_x64", True)  # as conftest: the h comparison needs float64

DATA = Path(__file__).resolve().parent / "data" / "phantom"
DUMP0, DUMP2, EVFILE = DATA / "ns1002_00000", DATA / "ns1002_00002", DATA / "ns1002_sfmm.ev"


@pytest.fixture(scope="module")
def star():
    return fio.read_phantom(DUMP0)


def _write_kwargs(scene):
    m = scene.meta
    return dict(time=m["time"], u=m["u"], gamma=m["gamma"], hfact=m["hfact"],
                udist=m["units"]["udist"], umass=m["units"]["umass"],
                utime=m["units"]["utime"], ieos=m["ieos"], columns=m["columns"],
                header=m["header"], file_identifier=m["file_identifier"])


# --- reading PHANTOM dumps ------------------------------------------------------------------------

def test_public_face():
    assert sorted(fio.__all__) == sorted(["read_phantom", "write_phantom", "PhantomDumps",
                                          "read_ev", "write_ev", "ev_table_from_diagnostics",
                                          "self_potential_energy", "EV_COLUMNS"])


def test_read_phantom_gives_a_scene_of_the_dump(star):
    raw = sarracen.read_phantom(str(DUMP0))
    p = raw.params
    n = len(raw)
    assert star.n == n and star.name == DUMP0.name and star.hydro and star.gravity
    for arr, shape in ((star.positions, (n, 3)), (star.velocities, (n, 3)), (star.masses, (n,)),
                       (star.h, (n,)), (star.meta["u"], (n,))):
        assert arr.shape == shape and arr.dtype == np.float64
    np.testing.assert_array_equal(star.positions, raw[["x", "y", "z"]].to_numpy())
    np.testing.assert_array_equal(star.velocities, raw[["vx", "vy", "vz"]].to_numpy())
    np.testing.assert_array_equal(star.h, raw["h"].to_numpy().astype(np.float64))
    np.testing.assert_array_equal(star.meta["u"], raw["u"].to_numpy())
    assert np.all(star.masses == p["massoftype"])
    assert star.masses.sum() == pytest.approx(p["mtot_in"], rel=1e-12)  # PHANTOM's own total
    assert star.params.gamma == p["gamma"] and star.params.h_fact == p["hfact"]
    m = star.meta
    assert m["time"] == p["time"] and m["ieos"] == p["ieos"] == 2
    assert m["tolh"] == p["tolh"] and m["polyk"] == pytest.approx(p["RK2"] / 1.5, rel=1e-15)
    assert set(m["columns"]) == set(raw.columns) - {"x", "y", "z", "vx", "vy", "vz", "u", "h"}
    units = m["units"]
    assert (units["udist"], units["umass"], units["utime"]) == (p["udist"], p["umass"],
                                                                 p["utime"])
    assert units["G_is_one"] and units["utime_rel_diff"] < phantom_module.G_TOLERANCE
    assert units["G_code"] == pytest.approx(1.0, rel=2e-3)


def test_read_phantom_matches_k_to_the_adiabatic_state(star):
    m = star.meta
    rho = star.masses * (m["hfact"] / star.h) ** 3
    np.testing.assert_allclose(m["rho"], rho, rtol=1e-15)
    k_i = m["K_per_particle"]
    gamma = star.params.gamma
    # K_i rho^gamma is the adiabatic pressure (gamma - 1) rho u of every particle
    np.testing.assert_allclose(k_i * rho**gamma, (gamma - 1) * rho * m["u"], rtol=1e-13)
    assert star.params.K == np.median(k_i) == m["K_spread"]["median"]
    assert m["K_spread"]["min"] == k_i.min() and m["K_spread"]["max"] == k_i.max()
    # the n = 1 polytrope of R = 10 km has K = 2 R^2 / pi; the unrelaxed SPH star's median K is
    # 3.7 % above it (measured 65.99 vs 63.66)
    assert star.params.K == pytest.approx(2 * 10.0**2 / math.pi, rel=0.1)


def test_read_phantom_time_of_the_later_dump_is_the_ev_end():
    later = fio.read_phantom(DUMP2)
    assert later.meta["time"] == fio.read_ev(EVFILE)["time"][-1] > 0
    assert later.n == 1002


def test_fmmjax_density_reproduces_phantom_h():
    """fmmjax's h(rho) (M4 kernel, h = hfact (m/rho)^(1/3)) is PHANTOM's: solved from a guess
    10 % off, h agrees with the dumps' h. PHANTOM stops its h iteration at |dh|/h < tolh = 1e-4
    and stores h as 4-byte reals (6e-8); measured max |h - h_phantom| / h_phantom: 2.86e-6 at
    t = 0 (median 2.1e-8) and 9.0e-6 at t = 50, so the bound is 2e-5: twice the measurement,
    five times below tolh."""
    for path in (DUMP0, DUMP2):
        s = fio.read_phantom(path)
        rho, h, _ = sph.density(s.positions, s.masses, 1.1 * s.h, h_fact=s.params.h_fact)
        h = np.asarray(h)
        rel = np.abs(h - s.h) / s.h
        assert rel.max() < 2e-5 < s.meta["tolh"], (path.name, rel.max())
        np.testing.assert_allclose(np.asarray(rho), s.meta["rho"], rtol=6e-5)


def test_phantom_epot_is_the_direct_sum_plus_the_self_energy(star):
    """PHANTOM's epot at t = 0 (its .ev file) against fmmjax's direct sum over the dump's
    particles with the dump's h: equal once the softened self-energy is added (measured 2e-5
    apart, PHANTOM's tree error; 0.55% without it)."""
    from fmmjax import direct_gravity

    ev = fio.read_ev(EVFILE)
    _, phi = direct_gravity(star.positions, star.masses, star.h)
    e_pot = 0.5 * float(np.sum(star.masses * np.asarray(phi)))
    e_self = fio.self_potential_energy(star.masses, star.h)
    np.testing.assert_allclose(e_self, -0.7 * np.sum(star.masses**2 / star.h), rtol=1e-14)
    assert abs(e_pot + e_self - ev["epot"][0]) < 1e-4 * abs(ev["epot"][0])
    assert abs(e_pot - ev["epot"][0]) > 4e-3 * abs(ev["epot"][0])
    with pytest.raises(ValueError, match="h must be > 0"):
        fio.self_potential_energy(star.masses, -star.h)


def test_read_phantom_warns_when_g_is_not_one(tmp_path):
    sdf = sarracen.read_phantom(str(DUMP0))
    sdf.params["utime"] = sdf.params["utime"] * 1.01
    sarracen.write_phantom(str(tmp_path / "off"), sdf)
    with pytest.warns(UserWarning, match="G = 1"):
        s = fio.read_phantom(tmp_path / "off")
    assert not s.meta["units"]["G_is_one"]
    assert s.meta["units"]["utime_rel_diff"] == pytest.approx(0.01, rel=1e-3)


def test_read_phantom_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="read_phantom: path"):
        fio.read_phantom(tmp_path / "missing_00000")
    data = DUMP0.read_bytes()
    cuts = dict(empty=b"", header=data[:300], half=data[:len(data) // 2],
                last_bytes=data[:-8], foreign=b"# not a dump\n" * 40)
    for name, content in cuts.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=f"read_phantom: .*{name} is not a readable PHANTOM"):
            fio.read_phantom(tmp_path / name)


# --- writing PHANTOM dumps ------------------------------------------------------------------------

def _particles(n=64, seed=3, gamma=5.0 / 3.0, hfact=1.2, k0=7.5):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    v = rng.normal(size=(n, 3)) * 0.1
    m = np.full(n, 1.0 / n)
    h = rng.uniform(0.3, 0.9, n).astype(np.float32).astype(np.float64)  # exact in 4 bytes
    rho = m * (hfact / h) ** 3
    u = k0 * rho ** (gamma - 1) / (gamma - 1)
    return x, v, m, h, u


def test_write_phantom_round_trip(tmp_path):
    x, v, m, h, u = _particles()
    iorig = np.arange(1, len(m) + 1, dtype=np.int64)
    alpha = np.linspace(0, 1, len(m)).astype(np.float32)
    path = tmp_path / "synthetic_00000"
    fio.write_phantom(path, x, v, m, h, time=12.5, u=u, gamma=5.0 / 3.0, hfact=1.2, udist=1e5,
                      umass=1.9891e33, polyk=0.25, tolh=1e-4,
                      columns=dict(iorig=iorig, alpha=alpha), header=dict(C_cour=0.3))
    raw = sarracen.read_phantom(str(path))
    for name, want in (("x", x[:, 0]), ("y", x[:, 1]), ("z", x[:, 2]), ("vx", v[:, 0]),
                       ("vy", v[:, 1]), ("vz", v[:, 2]), ("u", u), ("iorig", iorig),
                       ("alpha", alpha)):
        np.testing.assert_array_equal(raw[name].to_numpy(), want, err_msg=name)
        assert raw[name].dtype == want.dtype, name
    assert raw["h"].dtype == np.float32  # PHANTOM's 4-byte h
    np.testing.assert_array_equal(raw["h"].to_numpy(), h.astype(np.float32))
    p = raw.params
    utime = math.sqrt(1e15 / (phantom_module.G_CGS * 1.9891e33))
    assert (p["time"], p["gamma"], p["hfact"], p["udist"], p["umass"], p["utime"]) == (
        12.5, 5.0 / 3.0, 1.2, 1e5, 1.9891e33, utime)
    assert (p["ieos"], p["nparttot"], p["massoftype"], p["tolh"], p["C_cour"]) == (
        2, len(m), m[0], 1e-4, 0.3)
    assert p["RK2"] == 1.5 * 0.25
    assert p["umagfd"] == pytest.approx(math.sqrt(4 * math.pi * 1.9891e33 / 1e5) / utime,
                                        rel=1e-15)
    assert p["file_identifier"].startswith("FT:Phantom")
    s = fio.read_phantom(path)
    np.testing.assert_array_equal(s.positions, x)
    np.testing.assert_array_equal(s.velocities, v)
    np.testing.assert_array_equal(s.masses, m)
    np.testing.assert_array_equal(s.h, h)
    np.testing.assert_array_equal(s.meta["u"], u)
    assert s.meta["time"] == 12.5 and s.meta["units"]["G_is_one"]
    assert s.params.gamma == 5.0 / 3.0 and s.params.h_fact == 1.2
    np.testing.assert_allclose(s.meta["K_per_particle"], 7.5, rtol=1e-13)  # u was set from K
    assert s.params.K == pytest.approx(7.5, rel=1e-13)


def test_write_phantom_rounds_h_to_four_bytes(tmp_path):
    x, v, m, _, u = _particles(n=20)
    h = np.linspace(0.3, 0.9, 20) + 1e-9
    fio.write_phantom(tmp_path / "d", x, v, m, h, time=0.0, u=u, gamma=2.0, hfact=1.2,
                      udist=1e5, umass=1.9891e33)
    back = fio.read_phantom(tmp_path / "d").h
    np.testing.assert_array_equal(back, h.astype(np.float32).astype(np.float64))
    assert np.max(np.abs(back - h) / h) < 2.0**-24


def test_real_dump_written_and_read_again(star, tmp_path):
    path = tmp_path / "copy_00000"
    fio.write_phantom(path, star.positions, star.velocities, star.masses, star.h,
                      **_write_kwargs(star))
    a, b = sarracen.read_phantom(str(DUMP0)), sarracen.read_phantom(str(path))
    assert list(a.columns) == list(b.columns)
    for c in a.columns:
        assert a[c].dtype == b[c].dtype, c
        np.testing.assert_array_equal(a[c].to_numpy(), b[c].to_numpy(), err_msg=c)
    assert a.params.keys() == b.params.keys()
    for k, value in a.params.items():
        assert b.params[k] == value and type(b.params[k]) is type(value), k
    again = fio.read_phantom(path)
    for field in ("positions", "velocities", "masses", "h"):
        np.testing.assert_array_equal(getattr(again, field), getattr(star, field))
    assert again.params == star.params
    assert again.meta["K_spread"] == star.meta["K_spread"]


def test_other_equations_of_state(tmp_path):
    x, v, m, h, u = _particles(n=16)
    kw = dict(time=1.0, gamma=1.0, hfact=1.2, udist=1e5, umass=1.9891e33)
    fio.write_phantom(tmp_path / "iso", x, v, m, h, ieos=1, polyk=2.0, **kw)
    iso = fio.read_phantom(tmp_path / "iso")
    assert iso.params.K == 2.0 and iso.params.gamma == 1.0 and iso.meta["u"] is None
    fio.write_phantom(tmp_path / "other", x, v, m, h, u=u, ieos=12, **kw)
    with pytest.raises(ValueError, match="pass K"):
        fio.read_phantom(tmp_path / "other")
    assert fio.read_phantom(tmp_path / "other", K=3.0).params.K == 3.0


def test_write_phantom_errors_before_writing(tmp_path):
    x, v, m, h, u = _particles(n=8)
    kw = dict(time=0.0, u=u, gamma=2.0, hfact=1.2, udist=1e5, umass=1.9891e33)
    path = tmp_path / "bad"
    cases = [
        (dict(positions=x[:, :2]), "positions"),
        (dict(velocities=v[:4]), "velocities"),
        (dict(h=-h), "h"),
        (dict(masses=np.linspace(1, 2, 8)), "masses"),
        (dict(u=None), "needs u"),
        (dict(gamma=1.0), "gamma > 1"),
        (dict(utime=3e-6), "utime"),
        (dict(ieos=1), "polyk"),
        (dict(time=float("nan")), "time"),
        (dict(columns=dict(alpha_2=np.zeros(8, np.float32))), "alpha_2"),
        (dict(columns=dict(alpha=np.zeros(7))), "alpha"),
        (dict(header=dict(time=5.0)), "time"),
        (dict(header=dict(mass=1.0)), "mass"),
    ]
    for change, match in cases:
        args = dict(positions=x, velocities=v, masses=m, h=h, **kw)
        args.update(change)
        with pytest.raises(ValueError, match=match):
            fio.write_phantom(path, args.pop("positions"), args.pop("velocities"),
                              args.pop("masses"), args.pop("h"), **args)
        assert not path.exists()
    with pytest.raises(FileNotFoundError, match="directory"):
        fio.write_phantom(tmp_path / "no" / "dir", x, v, m, h, **kw)


# --- .ev files ------------------------------------------------------------------------------------

def test_read_phantom_ev_file():
    table = fio.read_ev(EVFILE)
    assert tuple(table) == fio.EV_COLUMNS
    lines = [ln for ln in EVFILE.read_text().splitlines() if ln.strip()]
    rows = len(lines) - 1
    assert all(a.shape == (rows,) and a.dtype == np.float64 for a in table.values())
    t = table["time"]
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert all(np.all(np.isfinite(a)) for a in table.values())
    np.testing.assert_allclose(table["etot"], table["ekin"] + table["etherm"] + table["epot"],
                               rtol=1e-9)  # PHANTOM's etot, to its 11 printed digits
    theirs = sarracen.read_phantom_ev(str(EVFILE))
    assert list(theirs.columns) == list(table)
    for c in table:
        np.testing.assert_array_equal(theirs[c].to_numpy(dtype=np.float64), table[c])


def test_write_ev_reproduces_phantom_file_byte_for_byte(tmp_path):
    zeros = fio.write_ev(tmp_path / "copy.ev", fio.read_ev(EVFILE))
    assert zeros == ()
    assert (tmp_path / "copy.ev").read_bytes() == EVFILE.read_bytes()


def test_write_ev_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    rows = 9
    table = {c: rng.normal(size=rows) * 10.0 ** rng.integers(-30, 30, rows)
             for c in fio.EV_COLUMNS if c not in ("emag", "angtot", "alpha max")}
    table["time"] = np.cumsum(rng.uniform(0.1, 1, rows))
    table["etot"][:4] = [1e-150, -3.5e200, 5e-324, 0.0]
    table["rmsmach"][:3] = [np.nan, np.inf, -np.inf]
    zeros = fio.write_ev(tmp_path / "run.ev", table)
    assert zeros == ("emag", "angtot", "alpha max")
    back = fio.read_ev(tmp_path / "run.ev")
    assert tuple(back) == fio.EV_COLUMNS
    for c in fio.EV_COLUMNS:
        if c in zeros:
            assert np.all(back[c] == 0.0), c
        else:  # 1pe18.10: 11 significant digits
            np.testing.assert_allclose(back[c], table[c], rtol=5e-11, atol=0, err_msg=c)
    header = (tmp_path / "run.ev").read_text().splitlines()[0]
    assert header.startswith("# [01        time]   [02        ekin]")
    assert header.endswith("[19   alpha max]  ") and len(header) == 1 + 19 * 19
    ordinary = {c: table[c] for c in ("time", "ekin", "epot")}
    fio.write_ev(tmp_path / "plain.ev", ordinary)
    theirs = sarracen.read_phantom_ev(str(tmp_path / "plain.ev"))
    assert list(theirs.columns) == list(fio.EV_COLUMNS)
    np.testing.assert_allclose(theirs["ekin"].to_numpy(dtype=float), table["ekin"], rtol=5e-11)


def test_ev_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown columns.*'energy'"):
        fio.write_ev(tmp_path / "a.ev", dict(time=[0.0], energy=[1.0]))
    with pytest.raises(ValueError, match="'time'"):
        fio.write_ev(tmp_path / "a.ev", dict(ekin=[0.0]))
    with pytest.raises(ValueError, match="'ekin'.*2 rows"):
        fio.write_ev(tmp_path / "a.ev", dict(time=[0.0, 1.0, 2.0], ekin=[0.0, 1.0]))
    with pytest.raises(ValueError, match="one-dimensional"):
        fio.write_ev(tmp_path / "a.ev", dict(time=np.zeros((2, 2))))
    assert not (tmp_path / "a.ev").exists()
    with pytest.raises(FileNotFoundError):
        fio.read_ev(tmp_path / "missing.ev")
    (tmp_path / "nohead.ev").write_text("  1.0E+00  2.0E+00\n")
    with pytest.raises(ValueError, match="header"):
        fio.read_ev(tmp_path / "nohead.ev")
    (tmp_path / "short.ev").write_text(ev_module.format_ev_header(["time", "ekin"]) +
                                       "\n  0.0E+00  1.0E+00\n  1.0E+00\n")
    with pytest.raises(ValueError, match="line 3 has 1 values for 2 columns"):
        fio.read_ev(tmp_path / "short.ev")


def _diagnostics(steps=6, n=40, seed=2):
    """Per-step diagnostics as fmmjax's integrator defines them, from random particle states;
    also returns the states for checks computed independently."""
    rng = np.random.default_rng(seed)
    m = np.full(n, 1.0 / n)
    xs = rng.normal(size=(steps, n, 3))
    vs = rng.normal(size=(steps, n, 3)) * 0.01
    rho = rng.uniform(1e-4, 1e-3, (steps, n))
    diag = dict(t=np.linspace(0, 5, steps), dt=np.full(steps, 1.0),
                com=np.einsum("i,sij->sj", m, xs) / m.sum(),
                com_velocity=np.einsum("i,sij->sj", m, vs) / m.sum(),
                momentum=np.einsum("i,sij->sj", m, vs), net_force=np.zeros((steps, 3)),
                e_kin=0.5 * np.einsum("i,sij->s", m, vs * vs), e_therm=rng.uniform(1, 2, steps),
                e_pot=-rng.uniform(3, 4, steps))
    return diag, m, xs, vs, rho


def test_ev_table_from_diagnostics(tmp_path):
    diag, m, xs, vs, rho = _diagnostics()
    assert {"t", "dt", "com", "momentum", "e_kin", "e_therm", "e_pot"} <= set(DIAGNOSTIC_NAMES)
    diag["angular_momentum"] = np.einsum("i,sij->sj", m, np.cross(xs, vs))
    table = fio.ev_table_from_diagnostics(diag, masses=m, rho=rho)
    np.testing.assert_array_equal(table["time"], diag["t"])
    np.testing.assert_allclose(table["etot"], diag["e_kin"] + diag["e_therm"] + diag["e_pot"],
                               rtol=1e-15)
    np.testing.assert_allclose(table["totmom"],
                               [np.linalg.norm((m[:, None] * v).sum(0)) for v in vs], rtol=1e-12)
    np.testing.assert_allclose(table["angtot"], np.linalg.norm(diag["angular_momentum"], axis=1))
    np.testing.assert_allclose(np.stack([table[c] for c in ("xcom", "ycom", "zcom")], 1),
                               [(m[:, None] * x).sum(0) / m.sum() for x in xs], rtol=1e-12)
    # PHANTOM's vrms: sqrt(sum v^2 / N)
    np.testing.assert_allclose(table["vrms"], np.sqrt((vs**2).sum(axis=2).mean(axis=1)),
                               rtol=1e-12)
    np.testing.assert_array_equal(table["rho max"], rho.max(axis=1))
    np.testing.assert_allclose(table["rho ave"], rho.mean(axis=1), rtol=1e-15)
    zeros = fio.write_ev(tmp_path / "fmm.ev", table)
    assert zeros == ev_module.ZERO_COLUMNS
    back = fio.read_ev(tmp_path / "fmm.ev")
    np.testing.assert_allclose(back["vrms"], table["vrms"], rtol=5e-11)

    bare = {k: v for k, v in diag.items() if k != "angular_momentum"}
    zeros = fio.write_ev(tmp_path / "bare.ev", fio.ev_table_from_diagnostics(bare))
    assert set(zeros) == set(ev_module.ZERO_COLUMNS) | {"angtot", "rho max", "rho ave", "vrms"}
    unequal = m * np.linspace(0.5, 1.5, len(m))
    assert "vrms" not in fio.ev_table_from_diagnostics(bare, masses=unequal)
    given = dict(bare, rho_max=rho.max(axis=1), rho_mean=rho.mean(axis=1))
    assert np.array_equal(fio.ev_table_from_diagnostics(given)["rho max"], rho.max(axis=1))

    with pytest.raises(ValueError, match="'e_pot'"):
        fio.ev_table_from_diagnostics({k: v for k, v in bare.items() if k != "e_pot"})
    with pytest.raises(ValueError, match="'com'.*shape"):
        fio.ev_table_from_diagnostics(dict(bare, com=bare["com"][:, :2]))
    with pytest.raises(ValueError, match="twice"):
        fio.ev_table_from_diagnostics(given, rho=rho)
    with pytest.raises(ValueError, match="rho must be"):
        fio.ev_table_from_diagnostics(bare, masses=m, rho=rho[:, :5])


# --- python -m fmmjax compare ---------------------------------------------------------------------

def _fmmjax_like_ev(path, drift=1e-3):
    """A run whose centre of mass moves by ``drift`` per unit time along x and whose energy
    loses 1e-4 of itself per unit time."""
    t = np.linspace(0.0, 40.0, 17)
    etot = -0.05 * (1 - 1e-4 * t)
    fio.write_ev(path, dict(time=t, etot=etot, epot=etot, totmom=1e-9 * t, angtot=1e-8 * t,
                            xcom=0.5 + drift * t, ycom=np.full_like(t, -0.25),
                            zcom=np.zeros_like(t)))
    return t, etot


def _printed_rows(out):
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0] not in ("file", "---"):
            rows[cells[0]] = cells[1:]
    return rows


def test_compare_main_draws_and_tabulates(tmp_path, capsys):
    t, etot = _fmmjax_like_ev(tmp_path / "fmm.ev")
    png = tmp_path / "cmp.png"
    rc = compare.main([str(EVFILE), str(tmp_path / "fmm.ev"), "--out", str(png),
                       "--labels", "phantom", "fmmjax"])
    out = capsys.readouterr().out
    assert rc == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    rows = _printed_rows(out)
    assert set(rows) == {"phantom", "fmmjax"}
    real = fio.read_ev(EVFILE)
    com = np.stack([real[c] for c in ("xcom", "ycom", "zcom")], 1)
    want = {"phantom": (len(real["time"]), real["time"][-1], np.linalg.norm(com[-1] - com[0]),
                        real["totmom"].max(),
                        np.max(np.abs(real["etot"] - real["etot"][0]) / abs(real["etot"][0]))),
            "fmmjax": (len(t), t[-1], 1e-3 * t[-1], 1e-9 * t[-1], 1e-4 * t[-1])}
    for label, (n, t_end, disp, mom, de) in want.items():
        cells = rows[label]
        assert int(cells[0]) == n and float(cells[1]) == pytest.approx(t_end, rel=1e-3)
        for cell, value in zip(cells[2:], (disp, mom, de)):
            assert float(cell) == pytest.approx(value, rel=2e-3), (label, cells)


def test_compare_through_the_cli_and_its_errors(tmp_path, capsys, monkeypatch):
    _fmmjax_like_ev(tmp_path / "a.ev")
    monkeypatch.chdir(tmp_path)
    assert cli_main(["compare", "a.ev", str(EVFILE)]) == 0  # default --out compare.png
    assert (tmp_path / "compare.png").stat().st_size > 0
    assert "| a.ev |" in capsys.readouterr().out
    assert compare.main(["missing.ev"]) == 2
    assert "missing.ev" in capsys.readouterr().err
    (tmp_path / "few.ev").write_text(ev_module.format_ev_header(["time", "ekin"]) +
                                     "\n  0.0E+00  1.0E+00\n")
    assert compare.main(["few.ev"]) == 2
    assert "etot" in capsys.readouterr().err
    assert compare.main(["a.ev", "--out", str(tmp_path / "no" / "f.png")]) == 2
    with pytest.raises(SystemExit) as exit_info:
        compare.main(["a.ev", "--labels", "one", "two"])
    assert exit_info.value.code == 2
