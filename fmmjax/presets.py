"""Run presets: named sets of :func:`fmmjax.simulate` options.

:data:`PHANTOM` is every choice of the PHANTOM run that the paper (Potashov 2024) measured,
at once -- the closest model of that run that fmmjax has::

    star = fmmjax.scenes.neutron_star(1000, lattice="closepacked")   # PHANTOM's setup
    state, diags = fmmjax.simulate(star, 1000.0, **fmmjax.PHANTOM)

(or a scene from a real dump, :func:`fmmjax.io.read_phantom`). Override single choices with
``{**fmmjax.PHANTOM, "theta": 0.3}``. What each entry models:

* ``walk="phantom"``, ``mac="source"``: PHANTOM's leaf <- node walk (its ``getneigh``) with the
  opening criterion theta^2 r^2 < s_n^2 (eq. 4, PHANTOM v2025; the later fallback test is
  ``mac="pair"``), ``theta=0.5`` = PHANTOM's default ``tree_accuracy``;
* ``kernel="stepwise"``: PHANTOM's ``compute_fnode`` / ``expand_fgrav_in_taylor_series``
  (eq. 6-8);
* ``split="com"``, ``leaf_size=10``: PHANTOM's kd-tree, nodes of more than ``minpart`` = 10
  particles split at their centre of mass along the longest axis (``kdtree.F90``), rebuilt
  every step;
* ``energy="adiabatic"``, ``viscosity="switch"``: ``ieos = 2`` with PdV and shock heating and
  artificial conductivity (alphau = 1), the Cullen & Dehnen switch between alpha = 0 and
  alphamax = 1, beta = 2 (the scene's SPH parameters carry alpha_min, alpha_max, beta);
* ``softening_grad_h=True``: the grad-h term of the adaptive gravitational softening
  (Price & Monaghan 2007; PHANTOM's ``gradsoft``);
* ``c_cour=0.3``, ``c_force=0.25``: PHANTOM's default step factors.

PHANTOM v2026 replaced the leaf <- node walk by a symmetric one (Bernard et al. 2026); its
counterpart here is ``{**PHANTOM, "walk": "mutual", "kernel": "symmetric", "order": 3}``.
What still differs from PHANTOM's run is listed in ``docs/results.md`` ("Which of PHANTOM's
choices moves the drift").
"""
from __future__ import annotations

from types import MappingProxyType

__all__ = ["PHANTOM", "PRESETS"]

PHANTOM = MappingProxyType(dict(
    walk="phantom", mac="source", theta=0.5, kernel="stepwise", split="com", leaf_size=10,
    energy="adiabatic", viscosity="switch", softening_grad_h=True, c_cour=0.3, c_force=0.25))

PRESETS = MappingProxyType({"phantom": PHANTOM})
