"""Pins what mjxbench reads from MJX's internals (mjxbench/envs/_mjx.py): an MJX upgrade that moves
or changes them fails here, by name, instead of deep inside the env's step."""

import subprocess
import sys

import jax
import mujoco
import numpy as np

from mjxbench.envs._mjx import contacts, efc_force, mjx

BOX_ON_PLANE = """
<mujoco>
  <option timestep="0.005"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="box" pos="0 0 0.05">
      <freejoint/>
      <geom name="box" type="box" size="0.05 0.05 0.05" mass="2.0"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_contacts_and_constraint_forces_carry_a_resting_box():
    model = mujoco.MjModel.from_xml_string(BOX_ON_PLANE)
    m = mjx.put_model(model)
    d = mjx.put_data(model, mujoco.MjData(model))
    d = jax.jit(lambda d: jax.lax.fori_loop(0, 200, lambda _, d: mjx.step(m, d), d))(d)
    c = contacts(d)
    for field in ("geom1", "geom2", "dist", "frame", "dim", "efc_address"):
        assert hasattr(c, field), f"MJX contact lost {field!r}"
    forces = np.asarray(efc_force(d))
    assert forces.ndim == 1 and forces.shape[0] > 0
    # A resting box: the normal rows of its floor contacts carry its weight (pyramidal cone: the
    # normal force of a contact is the sum of its 2(dim-1) rows).
    adr, dim = np.asarray(c.efc_address), np.asarray(c.dim)
    active = (adr >= 0) & (np.asarray(c.dist) < 1e-3)
    normal = sum(forces[a : a + 2 * (k - 1)].sum() for a, k in zip(adr[active], dim[active], strict=True))
    np.testing.assert_allclose(normal, 2.0 * 9.81, rtol=0.05)


def test_importing_the_env_prints_no_warp_noise():
    out = subprocess.run([sys.executable, "-c", "import mjxbench.envs"], capture_output=True, text=True, check=True)
    assert "Failed to import" not in out.stdout + out.stderr
