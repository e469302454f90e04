"""The one place where each law's compiled functions are registered for the kernel.

Adding a law: write its module (a :class:`~nhstab.controllers.base.Controller` subclass with a
unique ``code`` and a compiled ``law``), add one branch below, and a config file under
``conf/controller/`` whose ``_target_`` names the class.
"""

from numba import njit

from . import asmc, asmc_bf, backstepping, linear, sigma_process


@njit(cache=True, inline="always")
def control_law(code, t, tf, x, z, p, u, dz, aux, work):
    """Evaluate law ``code`` at (t, x, z): writes u = (v1, v2, w), dz and aux."""
    if code == 0:
        linear.law(t, tf, x, z, p, u, dz, aux, work)
    elif code == 1:
        backstepping.law(t, tf, x, z, p, u, dz, aux, work)
    elif code == 2:
        asmc.law(t, tf, x, z, p, u, dz, aux, work)
    elif code == 3:
        asmc_bf.law(t, tf, x, z, p, u, dz, aux, work)
    elif code == 4:
        sigma_process.law(t, tf, x, z, p, u, dz, aux, work)


@njit(cache=True, inline="always")  # as a call, its array arguments cost refcounts
def discrete_update(code, t, x, z, p, first):
    """Update the discrete state of law ``code`` at an evaluation instant."""
    if code == 4:
        sigma_process.update(t, x, z, p, first)
