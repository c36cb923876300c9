"""ccbf-env: robot formations under Pymunk physics with a collaborative CBF safety shield."""

from __future__ import annotations

from ccbf_env.cbf.config import ShieldConfig
from ccbf_env.errors import ActionError, CCBFError, ConfigError, DependencyNotInstalled, SolverError
from ccbf_env.scenarios import SCENARIOS, Scenario, make_scenario
from ccbf_env.shield import SHIELD_MODES, Certificate, SafetyShield, ShieldOutput

__version__ = "0.1.0"

__all__ = [
    "SCENARIOS", "SHIELD_MODES", "ActionError", "CCBFError", "Certificate", "ConfigError",
    "DependencyNotInstalled", "SafetyShield", "Scenario", "ShieldConfig", "ShieldOutput",
    "SolverError", "__version__", "make_scenario",
]
