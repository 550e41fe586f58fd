"""finetune_flow_head.py with the action expert's state input padded by 42 constant features.

    PAD=ones|zeros python results/ground_gate/state_input_pad.py <finetune_flow_head.py flags>

On ground the fixture never moves, so `--data.extra-state target` adds 9 constant dimensions: after
the 6-octave encoding, 54 features that are 1 (cos 0) and 63 that are 0. PAD=ones adds 42 constant
ones (a constant input: a second, randomly initialised bias); PAD=zeros adds 42 zeros, which carry
no signal and get no gradient, so all they change is the fan-in that scales the state MLP's initial
weights (lecun_normal: 1 / sqrt(fan_in)). results/ground_gate/README.md, session 19, says what each did.
"""

import os
import runpy
import sys

import mjxbench  # noqa: F401  (CPU XLA flags before JAX starts)
import jax.numpy as jnp

from mjxbench.vla import flow_head

PAD_WIDTH = 42
encode, pad = flow_head.fourier_features, os.environ.get("PAD")
if pad not in ("ones", "zeros"):
    sys.exit(f"PAD={pad!r}: set PAD=ones or PAD=zeros")


def padded(x, octaves):
    features = encode(x, octaves)
    extra = (jnp.ones if pad == "ones" else jnp.zeros)((*features.shape[:-1], PAD_WIDTH), features.dtype)
    return jnp.concatenate([features, extra], axis=-1)


flow_head.fourier_features = padded
sys.argv = ["experiments/finetune_flow_head.py", *sys.argv[1:]]
runpy.run_path("experiments/finetune_flow_head.py", run_name="__main__")
