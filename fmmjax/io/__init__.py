"""PHANTOM in and out: dumps (:mod:`fmmjax.io.phantom`, through sarracen) and ``.ev`` files
(:mod:`fmmjax.io.ev`), so that a PHANTOM star can be run by fmmjax and the runs compared.

- :func:`read_phantom` a dump -> :class:`fmmjax.scenes.Scene`; :func:`write_phantom` particle
  arrays -> a dump that sarracen (and PHANTOM) read; :class:`PhantomDumps` the snapshots of a
  run (``simulate(..., save_times=..., dumps=prefix)``) as numbered dumps;
- :func:`read_ev`, :func:`write_ev` PHANTOM's ``.ev`` text files (:data:`EV_COLUMNS`);
  :func:`ev_table_from_diagnostics` maps :func:`fmmjax.integrator.simulate`'s diagnostics to them
  (PHANTOM's epot also counts the self-energy, :func:`self_potential_energy`);
- ``python -m fmmjax compare A.ev B.ev ...`` draws them on one figure (:mod:`fmmjax.lab.compare`).

The dump functions need the ``phantom`` extra (``pip install "fmmjax[phantom]"``: sarracen and
scikit-learn), imported only when they are called.
"""
from .ev import EV_COLUMNS, ev_table_from_diagnostics, read_ev, self_potential_energy, write_ev
from .phantom import PhantomDumps, read_phantom, write_phantom

__all__ = ["read_phantom", "write_phantom", "PhantomDumps", "read_ev", "write_ev",
           "ev_table_from_diagnostics", "self_potential_energy", "EV_COLUMNS"]
