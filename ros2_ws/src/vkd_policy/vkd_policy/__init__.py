"""vkd_policy: the frozen NatureCNN encoder, the five distilled heads (classical MLPs and VQCs with an
exact fused simulator), policy checkpoints and composition, and the ``head_node``.

Public API: ``make_head(name, n_actions, backend=...)`` and ``load_policy(path)``.
"""
from vkd_policy.heads import BACKENDS, HEAD_NAMES, count_parameters, make_head
from vkd_policy.policy import Policy, load_policy

__all__ = ["BACKENDS", "HEAD_NAMES", "Policy", "count_parameters", "load_policy", "make_head"]
__version__ = "0.1.0"
