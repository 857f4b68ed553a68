"""The far-field interaction kernels, behind one interface (falcON's ``GravIact`` role).

A :class:`Kernel` is a static description of which terms of the double Taylor series of
G(r + x - y) (eq. 21) are kept: the set of order pairs (|k|, |m|) of local index k (receiver)
and source-moment index m. The walk (tree code) decides *which* cell pairs interact; the kernel
decides *how*. Kernels are frozen dataclasses, hashable, so they can be static jit arguments.

* ``symmetric`` of order p (Dehnen 2000/2002; eq. 26-28): total-order truncation
  |k| + |m| <= p. Accelerations use |n| + |m| <= p - 1 with k = n + e_i, potentials the full
  order p. Derivatives of G up to order p.
* ``stepwise`` (PHANTOM's legacy M2L, eq. 6-8, ``compute_fnode``): source monopole and
  quadrupole (|m| <= 2), then the second-order Taylor expansion of that acceleration about the
  receiver centre (|n| <= 2, so |k| <= 3): the p = 5 series with all octupole and higher terms
  in x and y dropped (eq. 29-31). Derivatives up to order 5, powers of 1/r up to 6.

Both truncation sets are symmetric under (receiver order n = |k| - 1) <-> (source order m), which
is why a mutual pair of cells obeys Newton's third law for either kernel (section 3, eq. 20).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from . import expansion
from .green import green_derivatives

__all__ = ["Kernel", "symmetric_kernel", "stepwise_kernel", "get_kernel", "KERNEL_NAMES",
           "MAX_ORDER", "pair_energy", "angular_corrections"]

KERNEL_NAMES = ("symmetric", "stepwise")
MAX_ORDER = 10


@dataclasses.dataclass(frozen=True)
class Kernel:
    """A truncation of the Cartesian double Taylor series (static, hashable).

    name: ``"symmetric"``, ``"stepwise"`` or a custom label.
    local_order: K, the degree of the local (potential) polynomial about the receiver centre.
    multipole_order: the highest source moment order used.
    allowed: the kept order pairs (|k|, |m|), |k| <= K.
    """

    name: str
    local_order: int
    multipole_order: int
    allowed: frozenset

    @property
    def derivative_order(self) -> int:
        """Highest order of d^n G needed: max |k| + |m| over the kept pairs."""
        return max(a + b for a, b in self.allowed)

    @property
    def plan(self):
        return expansion.m2l_plan(self.local_order, self.multipole_order, self.allowed)

    def restricted(self, max_receiver: int, max_source: int, name: str | None = None) -> "Kernel":
        """This series with receiver (acceleration) orders |n| = |k| - 1 > max_receiver and
        source orders |m| > max_source dropped (the construction of eq. 29-31)."""
        kept = frozenset((a, b) for a, b in self.allowed
                         if a - 1 <= max_receiver and b <= max_source)
        return Kernel(name or f"{self.name}-restricted", min(self.local_order, max_receiver + 1),
                      min(self.multipole_order, max_source), kept)

    # --- the interface the walks call -------------------------------------------------------
    def derivatives(self, r, eps=None, green: str = "newtonian"):
        """d^n G(r) for |n| <= derivative_order (r = z_receiver - z_source, shape (3,))."""
        return green_derivatives(r, self.derivative_order, eps=eps, green=green)

    def p2m(self, positions, masses, centre):
        """Source moments about ``centre`` (normally the centre of mass), eq. (7)/(28)."""
        return expansion.p2m(positions, masses, centre, self.multipole_order)

    def m2m(self, moments, shift):
        """Child moments re-centred on the parent; shift = child centre - parent centre."""
        return expansion.m2m(moments, shift, self.multipole_order)

    def m2l(self, derivs, moments):
        """Local coefficients at the receiver from source moments (eq. 27 / eq. 6)."""
        return expansion.m2l(derivs, moments, self.plan, self.local_order)

    def m2l_mutual(self, derivs, moments_a, moments_b):
        """(L_A, L_B) for a mutual pair from one derivative set at r = z_A - z_B."""
        return expansion.m2l_mutual(derivs, moments_a, moments_b, self.plan, self.local_order)

    def l2l(self, local, shift):
        """Local coefficients re-centred; shift = new centre - old centre (exact)."""
        return expansion.l2l(local, shift, self.local_order)

    def l2p(self, local, offset):
        """(acceleration (3,), potential) at ``offset`` from the expansion centre (eq. 26/8)."""
        return expansion.l2p(local, offset, self.local_order)

    def num_locals(self) -> int:
        from .multiindex import num_components

        return num_components(self.local_order)


@functools.lru_cache(maxsize=None)
def symmetric_kernel(order: int) -> Kernel:
    """Dehnen's total-order-p kernel, 1 <= p <= MAX_ORDER (eq. 26-28)."""
    if not (isinstance(order, int) and 1 <= order <= MAX_ORDER):
        raise ValueError(f"order must be an int in [1, {MAX_ORDER}], got {order!r}")
    kept = frozenset((a, b) for a in range(order + 1) for b in range(order + 1) if a + b <= order)
    return Kernel("symmetric", order, order, kept)


@functools.lru_cache(maxsize=None)
def stepwise_kernel() -> Kernel:
    """PHANTOM's stepwise kernel: quadrupole source, 2nd-order Taylor of the acceleration."""
    kept = frozenset((a, b) for a in range(4) for b in range(3))
    return Kernel("stepwise", 3, 2, kept)


def get_kernel(name: str, order: int = 3) -> Kernel:
    """Kernel by name: ``"symmetric"`` (with ``order``) or ``"stepwise"`` (order ignored)."""
    if name == "symmetric":
        return symmetric_kernel(order)
    if name == "stepwise":
        return stepwise_kernel()
    raise ValueError(f"kernel must be one of {KERNEL_NAMES}, got {name!r}")


# --- helpers used by the pair experiments and tests ----------------------------------------

def cell_field(kernel: Kernel, receivers, source_positions, source_masses):
    """Far-field accelerations (n, 3) and potentials (n,) at ``receivers`` from one source cell,
    expanded about the source's and the receivers' centres of mass: P2M -> M2L -> L2P.

    ``receivers`` is a tuple (positions (n, 3), masses (n,)); the receiver masses define the
    receiver centre only.
    """
    rec_pos, rec_m = receivers
    z_b = expansion.centre_of_mass(source_positions, source_masses)
    z_a = expansion.centre_of_mass(rec_pos, rec_m)
    moments = kernel.p2m(source_positions, source_masses, z_b)
    local = kernel.m2l(kernel.derivatives(z_a - z_b), moments)
    return jax.vmap(lambda x: kernel.l2p(local, x))(rec_pos - z_a)


def cell_force(kernel: Kernel, receiver_positions, receiver_masses, source_positions,
               source_masses):
    """Total force sum_(x in A) m_x a(x) (3,) on cell A from cell B with ``kernel`` (eq. 20)."""
    acc, _ = cell_field(kernel, (receiver_positions, receiver_masses), source_positions,
                        source_masses)
    return receiver_masses @ acc



# --- angular momentum: the energy-gradient correction of a mutual pair -----------------------

def pair_energy(kernel: Kernel, z_a, moments_a, z_b, moments_b):
    """The truncated interaction energy of two cells, E = sum_k L_k(A) M_k(A) with the local
    coefficients L(A) = M2L(d G(z_a - z_b), M(B)) and the moments M_m = sum m y^m / m! (the
    kernel's order; (num_components,) each): sum_(x in A) m phi_A(x) of the L2P potential.
    For the symmetric kernel it is a full tensor contraction over |k| + |m| <= p, symmetric in
    A <-> B (the same from either side), and invariant under a common translation or rotation
    of both cells."""
    local = kernel.m2l(kernel.derivatives(z_a - z_b), moments_b)
    return local[: moments_a.shape[0]] @ moments_a


def angular_corrections(kernel: Kernel, z_a, moments_a, z_b, moments_b):
    """Uniform accelerations (c_a (3,), c_b (3,)) that make a mutual pair's forces the
    gradient of its :func:`pair_energy`: with f_i = m_i (a_i^L2P + c_A) for the particles of A
    (likewise B), f_i = -dE/dx_i exactly (moments and centres move with the particles), so the
    pair conserves linear *and* angular momentum at any order p (E is translation and rotation
    invariant): c_A = -(dE/dz_A + F_A^L2P) / M_A, F_A^L2P the total L2P force of A's local
    expansion on A. The symmetric kernel only: the stepwise kernel's E differs between the two
    sides (measured: -16.4949 against -16.5016 for two random clusters 4 apart). The
    correction is of the truncation order (|c| / |a| ~ 2e-3 at separation 4 for p = 3, where
    it cuts the pair's torque 1.7e-3 -> 3e-17; Marcello 2017 gives another correction)."""
    def energy_and_local(r):  # E(r = z_a - z_b) and A's local coefficients (one M2L)
        local = kernel.m2l(kernel.derivatives(r), moments_b)
        return local[: moments_a.shape[0]] @ moments_a, local

    # E depends on z_a - z_b only: dE/dz_a = dE/dr, dE/dz_b = -dE/dr
    g_a, local_a = jax.grad(energy_and_local, has_aux=True)(z_a - z_b)
    local_b = kernel.m2l(kernel.derivatives(z_b - z_a), moments_a)

    def l2p_force(local, moments):  # sum_i m_i a(y_i) = -d/ds sum_i m_i phi(y_i + s) at s = 0
        total = lambda s: kernel.l2l(local, s)[: moments.shape[0]] @ moments  # noqa: E731
        return -jax.grad(total)(jnp.zeros(3, local.dtype))

    f_a = l2p_force(local_a, moments_a)
    f_b = l2p_force(local_b, moments_b)
    return -(g_a + f_a) / moments_a[0], -(-g_a + f_b) / moments_b[0]
