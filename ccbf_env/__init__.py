"""ccbf-env: robot formations under Pymunk physics with a collaborative CBF safety shield.

Importing the package registers the environments (it never imports torch):

- PettingZoo: ``pettingzoo.make("parallel" | "aec", "ccbf_env/formation-v0", **kw)`` (PettingZoo
  1.27 and later; PettingZoo 1.26 has no registry). On every supported PettingZoo the factories
  build the same environments: ``ccbf_env.parallel_env(**kw)`` (also
  ``ccbf_env.formation_v0.parallel_env``), ``ccbf_env.formation_v0.env(**kw)`` (AEC) and
  ``ccbf_env.formation_v0.raw_env(**kw)``;
- Gymnasium: ``gymnasium.make("ccbf_env/LeaderFormation-v0", **kw)`` and
  ``gymnasium.make("ccbf_env/CentralFormation-v0", **kw)``; ``gymnasium.make_vec(id,
  num_envs=K, **kw)`` gives the batched vector env of either (:mod:`ccbf_env.vector_envs`).
"""

from __future__ import annotations

import gymnasium
import pettingzoo

from ccbf_env.cbf.config import SHIELD_MODES, ShieldConfig
from ccbf_env.cbf.params import BarrierParams, FormationModel, ShieldSetting
from ccbf_env.certificates import Certificate
from ccbf_env.env import FormationEnv
from ccbf_env.errors import (
    ActionError,
    CCBFError,
    ConfigError,
    DependencyNotInstalled,
    ShieldWarning,
)
from ccbf_env.formation_v0 import parallel_env
from ccbf_env.scenarios import SCENARIOS, Scenario, make_scenario
from ccbf_env.shield import SafetyShield, ShieldOutput

__version__ = "0.1.0"

__all__ = [
    "SCENARIOS", "SHIELD_MODES", "ActionError", "BarrierParams", "CCBFError", "Certificate",
    "ConfigError", "DependencyNotInstalled", "FormationEnv", "FormationModel", "SafetyShield",
    "Scenario", "ShieldConfig", "ShieldOutput", "ShieldSetting", "ShieldWarning", "__version__",
    "make_scenario", "parallel_env",
]

PETTINGZOO_ID = "ccbf_env/formation-v0"
GYMNASIUM_IDS = {
    "ccbf_env/LeaderFormation-v0": "ccbf_env.gym_envs:LeaderFormationEnv",
    "ccbf_env/CentralFormation-v0": "ccbf_env.gym_envs:CentralFormationEnv",
}
#: The batched vector env of each Gymnasium id (``gymnasium.make_vec``).
VECTOR_ENTRY_POINTS = {
    "ccbf_env/LeaderFormation-v0": "ccbf_env.vector_envs:LeaderFormationVectorEnv",
    "ccbf_env/CentralFormation-v0": "ccbf_env.vector_envs:CentralFormationVectorEnv",
}


def _register_environments() -> None:
    """Add the environments to PettingZoo's and Gymnasium's registries (once per process).

    PettingZoo's registry (``register``/``make``) exists from 1.27; on 1.26 only the Gymnasium
    ids are registered and the PettingZoo forms come from the factories.
    """
    for env_id, entry_point in GYMNASIUM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point,
                               vector_entry_point=VECTOR_ENTRY_POINTS[env_id])
    if not hasattr(pettingzoo, "register"):
        return
    if PETTINGZOO_ID not in pettingzoo.parallel_registry:
        pettingzoo.register("parallel", PETTINGZOO_ID,
                            entry_point="ccbf_env.formation_v0:parallel_env")
    if PETTINGZOO_ID not in pettingzoo.aec_registry:
        pettingzoo.register("aec", PETTINGZOO_ID, entry_point="ccbf_env.formation_v0:env")


_register_environments()
