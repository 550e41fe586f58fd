from mjxbench.envs import _mjx  # noqa: F401  (first: imports MJX quietly, before anything else does)
from mjxbench.envs.controllers import EE_DELTA, JOINT_DELTA, ControllerConfig
from mjxbench.envs.panel_env import OBS_KEYS, STATE_KEY, PanelEnv, State, make
