"""The MJX internals mjxbench relies on, in one place, so an MJX upgrade breaks here first.

`tests/test_mjx_internals.py` pins every attribute read below. Importing MJX through this module
also keeps it quiet: MJX prints "Failed to import warp" for its optional Warp backend, which
mjxbench does not use, on every command where warp is not installed.
"""

import contextlib
import importlib.util
import io

if importlib.util.find_spec("warp") is None:
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
else:  # installed: a failing Warp import is worth seeing
    from mujoco import mjx

__all__ = ["mjx", "contacts", "efc_force"]


def contacts(d: mjx.Data):
    """The JAX backend's contact slots (geom1, geom2, dist, frame, dim, efc_address...)."""
    return d._impl.contact


def efc_force(d: mjx.Data):
    """(nefc,) constraint forces of the last step (MJX keeps them in the backend's data)."""
    return d._impl.efc_force
