"""PPO-Lagrangian: the constrained-RL baseline, trained without the shield (``ccbf train --algo
ppo_lagrangian --shield none``).

The constrained problem is Safety-Gymnasium's: maximise the return subject to an expected cost
below a limit, the cost being the per-agent safe-RL ``cost`` of the infos (:mod:`ccbf_env.cost`:
1 on a step with a contact begun or a distance below a safety distance). Its Lagrangian
relaxation maximises ``E[sum r - lambda * c]`` over the policy and minimises it over
``lambda >= 0``:

- :class:`CostPenalty` wraps the VecEnv and hands PPO the reward ``r - lambda * c`` of every slot,
  so PPO's one critic learns the penalised return and its advantage is ``A_r - lambda * A_c``
  (the combined advantage of Ray, Achiam & Amodei's PPO-Lagrangian in Safety Gym, up to the
  ``1 + lambda`` scale that SB3's advantage normalisation removes);
- :class:`LagrangeMultiplierCallback` takes one projected dual-ascent step on ``lambda`` after
  each rollout: ``lambda <- clip(lambda + lr * (rate - cost_limit), 0, max)``, ``rate`` being the
  rollout's cost per agent-step.

The saved model is a plain PPO model: ``ccbf eval --policies sb3:path=...`` deploys it with or
without a shield like any other.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from training.config import LagrangianConfig


class CostPenalty(VecEnvWrapper):
    """Rewards ``r - multiplier * cost`` per slot, ``cost`` read from each slot's info (a robot's
    cost, or a Gymnasium view's (N,) costs summed); the rollout's costs are counted for
    :class:`LagrangeMultiplierCallback`."""

    def __init__(self, venv: VecEnv, multiplier: float) -> None:
        super().__init__(venv)
        self.multiplier = float(multiplier)
        self.cost_sum = 0.0
        self.slot_steps = 0

    def reset(self) -> VecEnvObs:
        """Reset the wrapped VecEnv."""
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        """Step the wrapped VecEnv and penalise each slot's reward by its cost."""
        observations, rewards, dones, infos = self.venv.step_wait()
        costs = np.array([np.sum(info["cost"]) for info in infos], dtype=np.float32)
        self.cost_sum += float(costs.sum())
        self.slot_steps += len(infos)
        return observations, rewards - np.float32(self.multiplier) * costs, dones, infos

    def take_cost_rate(self) -> float:
        """The cost per slot-step since the last call (0 before any step), and restart the
        count."""
        rate = self.cost_sum / self.slot_steps if self.slot_steps else 0.0
        self.cost_sum, self.slot_steps = 0.0, 0
        return rate


class LagrangeMultiplierCallback(BaseCallback):
    """One projected dual-ascent step on the :class:`CostPenalty` multiplier per rollout; logs
    ``lagrangian/multiplier`` and ``lagrangian/cost_rate`` and keeps them in ``history``."""

    def __init__(self, penalty: CostPenalty, config: LagrangianConfig) -> None:
        super().__init__()
        self.penalty = penalty
        self.config = config
        self.history: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        rate = self.penalty.take_cost_rate()
        config = self.config
        step = config.multiplier_lr * (rate - config.cost_limit)
        self.penalty.multiplier = float(np.clip(self.penalty.multiplier + step, 0.0,
                                                config.multiplier_max))
        self.logger.record("lagrangian/cost_rate", rate)
        self.logger.record("lagrangian/multiplier", self.penalty.multiplier)
        self.history.append({"timesteps": int(self.num_timesteps), "cost_rate": rate,
                             "multiplier": self.penalty.multiplier})
