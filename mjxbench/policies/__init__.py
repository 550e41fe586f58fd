"""Policies: the one interface (`core`) and trained policies as artifacts (`artifact`).

    from mjxbench.policies import Policy, stateless, load, save
"""

from mjxbench.policies.core import Policy, noop_policy, random_policy, stateless, switch_policy
from mjxbench.policies.artifact import ArtifactError, ArtifactSpec, load, read_spec, save

__all__ = ["Policy", "stateless", "switch_policy", "random_policy", "noop_policy", "ArtifactError", "ArtifactSpec", "load", "read_spec",
           "save"]
