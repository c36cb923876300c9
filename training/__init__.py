"""Training and evaluation; the only package that may import torch (and only where it trains).

``training`` is a generic top-level name: import from it explicitly.

- :mod:`training.config`: ``TrainConfig`` and the ``ccbf train`` subcommand (no torch);
- :mod:`training.train`: the PPO run and its outputs (torch, SB3);
- :mod:`training.rllib_train`: the same run on Ray RLlib (torch, Ray);
- :mod:`training.ray_backend`: Ray sessions and tasks (``ccbf eval --backend ray``);
- :mod:`training.sb3_vec_env`: the parameter-shared SB3 ``VecEnv`` over (env copy, agent) slots;
- :mod:`training.callbacks`: progress bar, training safety record, safety evaluation;
- :mod:`training.safety`: per-step safety summaries and Gymnasium wrappers (no torch);
- :mod:`training.experiment`: the documented shield-vs-none and correction-feedback studies;
- :mod:`training.evaluate`, :mod:`training.report`, :mod:`training.suites`: ``ccbf eval``
  (:mod:`training.report` also draws the learning curves).
"""
