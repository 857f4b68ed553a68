"""The PHANTOM preset: every choice of PHANTOM's run as simulate options and as ``drift
--phantom`` (the runs with all of them at once: test_energy_equation.py)."""
import inspect

import pytest

import fmmjax
from fmmjax.lab import drift_report


def test_every_entry_is_an_option_of_simulate_and_simulate_batch():
    for fn in (fmmjax.simulate, fmmjax.simulate_batch):
        assert set(fmmjax.PHANTOM) <= set(inspect.signature(fn).parameters)
    assert fmmjax.PHANTOM["split"] == "com" and fmmjax.PHANTOM["walk"] == "phantom"
    with pytest.raises(TypeError):
        fmmjax.PHANTOM["theta"] = 0.3  # read-only: override with {**PHANTOM, ...}


def test_drift_phantom_sets_every_choice_and_refuses_conflicts(tmp_path, capsys):
    assert drift_report.main(["--phantom", "--n", "300", "--t-end", "10", "--dry-run",
                              "--out", str(tmp_path)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert ("neutron_star_N300_phantom_stepwise_th0.5_s0_T10_closepacked_adiabatic_switch_gradh"
            "_com.nc: run") in line
    with pytest.raises(SystemExit):
        drift_report.main(["--phantom", "--walk", "mutual", "--dry-run", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        drift_report.main(["--phantom", "--preset", "sigma", "--dry-run"])
