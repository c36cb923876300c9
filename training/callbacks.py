"""SB3 callbacks for formation training: progress bar, training safety record, safety evaluation.

They read the per-step ``info["safety"]`` summaries (:mod:`training.safety`) that both the
parameter-shared adapter (:class:`training.sb3_vec_env.FormationVecEnv`) and the Gymnasium path
(:class:`training.safety.SafetyInfo`) write, and the ``info["episode"]`` / ``info["is_success"]``
entries at episode ends, so they work with either VecEnv.

The per-episode records and their summary (:func:`training.safety.summarize`) are defined in
:mod:`training.safety`, without SB3, so that the RLlib path (:mod:`training.rllib_train`) shares
them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import DISABLED, KVWriter

from ccbf_env.env import FormationEnv
from ccbf_env.progress import Progress
from ccbf_env.runner import AnyPolicy
from training.background import BackgroundWorker, background_available
from training.outputs import episodes_progress
from training.safety import SAFETY_KEY, EpisodeStats, policy_episodes, summarize


class EpisodeTracker:
    """Turns the infos of successive VecEnv steps into per-episode records.

    Slots whose info has ``"safety"`` are episode heads (every slot of a Gymnasium VecEnv, the
    first slot of each copy of :class:`FormationVecEnv`); an episode closes when its head is done
    and carries ``info["episode"]``.
    """

    def __init__(self) -> None:
        self.running: dict[int, EpisodeStats] = {}
        self.episodes: list[dict[str, Any]] = []

    def update(self, infos: Sequence[Mapping[str, Any]], dones: Sequence[bool],
               ) -> list[dict[str, Any]]:
        """Add one step; returns the episodes that ended in it."""
        ended = []
        for slot, info in enumerate(infos):
            if SAFETY_KEY not in info:
                continue
            stats = self.running.setdefault(slot, EpisodeStats())
            stats.update(info[SAFETY_KEY])
            if dones[slot] and "episode" in info:
                record = {"return": float(info["episode"]["r"]),
                          "finished": bool(info.get("is_success", False)), **stats.as_dict()}
                ended.append(record)
                del self.running[slot]
        self.episodes.extend(ended)
        return ended


class ProgressBarCallback(BaseCallback):
    """The project's progress bar (:class:`ccbf_env.progress.Progress`) over the agent-steps of
    ``learn`` (SB3's own needs ``rich``); with a ``recorder`` it says after each rollout how
    many training episodes have ended and which share of the last ones finished
    (:func:`training.outputs.episodes_progress`)."""

    def __init__(self, recorder: TrainingSafetyRecorder | None = None) -> None:
        super().__init__()
        self.recorder = recorder

    def _on_training_start(self) -> None:
        # On-policy algorithms stop at the first whole rollout past total_timesteps.
        rollout = getattr(self.model, "n_steps", 1) * self.training_env.num_envs
        total = -(-self.locals["total_timesteps"] // rollout) * rollout - self.model.num_timesteps
        self.pbar = Progress(total, "training", "step")
        self._on_rollout_end()

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        return True

    def _on_rollout_end(self) -> None:
        if self.recorder is not None:
            self.pbar.label(episodes_progress(self.recorder.episodes))

    def _on_training_end(self) -> None:
        self.pbar.close()


class TrainingSafetyRecorder(BaseCallback):
    """Records every training episode and the safety totals of all training steps.

    ``episodes`` holds per-episode records with ``timesteps`` (the agent-step count when it
    ended); ``totals`` covers every control period of every env copy, unfinished episodes
    included, so ``totals.contacts`` is the number of contacts during training. After each
    rollout it logs ``safety/contacts_total``, ``safety/rollout_contacts``,
    ``safety/rollout_min_margin``, ``safety/rollout_all_certified_rate``,
    ``safety/rollout_intervention_rate`` and ``safety/rollout_mean_correction``.
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.tracker = EpisodeTracker()
        self.totals = EpisodeStats()
        self.rollout = EpisodeStats()

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """The finished training episodes."""
        return self.tracker.episodes

    def _on_rollout_start(self) -> None:
        self.rollout = EpisodeStats()

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        for info in infos:
            if SAFETY_KEY in info:
                self.totals.update(info[SAFETY_KEY])
                self.rollout.update(info[SAFETY_KEY])
        for record in self.tracker.update(infos, self.locals["dones"]):
            record["timesteps"] = self.num_timesteps
        return True

    def _on_rollout_end(self) -> None:
        rollout = self.rollout.as_dict()
        self.logger.record("safety/contacts_total", self.totals.contacts)
        self.logger.record("safety/rollout_contacts", rollout["contacts"])
        if rollout["min_margin"] is not None:
            self.logger.record("safety/rollout_min_margin", rollout["min_margin"])
        for key in ("all_certified_rate", "intervention_rate", "mean_correction"):
            self.logger.record(f"safety/rollout_{key}", rollout[key])


class SafetyEvalCallback(BaseCallback):
    """Every ``eval_freq`` agent-steps, evaluate the policy and log returns with safety metrics.

    Logs ``eval/mean_return``, ``eval/safe_rate``, ``eval/finish_rate``, ``eval/success_rate``,
    ``eval/contacts``, ``eval/min_margin``, ``eval/all_certified_rate``,
    ``eval/intervention_rate`` and ``eval/mean_correction`` (see :func:`summarize`) at the
    evaluation's agent-step; ``history`` keeps each evaluation with its ``timesteps``. The
    episodes run through the episode runner (:func:`training.safety.policy_episodes`): with the
    SB3 model's policies, all ``n_episodes`` together on one batched core
    (:func:`ccbf_env.runner.run_episodes`), with the records of the episodes one after the
    other in ``eval_env``. SB3 calls callbacks while it collects a rollout, so a periodic
    evaluation sees the policy before that rollout's update; one more evaluation, of the final
    policy, runs at the end of training and is marked ``"final": True``.

    With ``background=True`` the evaluations run in one forked worker process
    (:class:`training.background.BackgroundWorker`), on another CPU core, while PPO goes on: at
    each evaluation the model's policy weights are sent to the worker, which loads them into its
    copy of the model and runs the same episodes, so every record is the one the in-process
    evaluation gives (tested). Results are logged and appended to ``history`` in order as they
    arrive, all of them before training ends. ``policy`` must act with the callback's model
    (``SB3Policy(model)``), whose weights are the ones sent.

    Parameters
    ----------
    eval_env : the parallel env the evaluations run in (the training env's settings, its own
        instance).
    policy : the model being trained as a policy of ``eval_env`` (it acts with the model's
        current weights).
    eval_freq : agent-steps between evaluations (rounded up to whole VecEnv steps); 0 evaluates
        only at the end.
    n_episodes : episodes per evaluation.
    seed : the seed of every evaluation's first reset, so all evaluations share starts.
    masked : zero the correction entries of the observations the policy sees.
    background : evaluate in a forked worker process (Linux; see
        :func:`training.background.background_available`).
    """

    def __init__(self, eval_env: FormationEnv, policy: AnyPolicy, eval_freq: int,
                 n_episodes: int = 2, seed: int | None = 0, masked: bool = False,
                 background: bool = False, verbose: int = 0) -> None:
        super().__init__(verbose)
        if eval_freq < 0 or n_episodes < 1:
            raise ValueError(f"eval_freq must be >= 0 and n_episodes >= 1, got {eval_freq} and "
                             f"{n_episodes}")
        if background and not background_available():
            raise ValueError("background evaluation needs the fork start method (Linux) and a "
                             "process that may have children")
        self.eval_env = eval_env
        self.policy = policy
        self.eval_freq = eval_freq
        self.n_episodes = n_episodes
        self.seed = seed
        self.masked = masked
        self.background = background
        self.history: list[dict[str, Any]] = []
        self._next_eval = eval_freq
        self._worker: BackgroundWorker | None = None
        self._submitted: list[tuple[int, bool]] = []  # (timesteps, final) of pending results

    def _on_training_start(self) -> None:
        self.close()  # a worker left by an interrupted earlier learn
        if self.background:
            self._worker = BackgroundWorker(self._run_snapshot, "background evaluation")

    def _on_step(self) -> bool:
        if self.eval_freq and self.num_timesteps >= self._next_eval:
            while self._next_eval <= self.num_timesteps:
                self._next_eval += self.eval_freq
            self._start_evaluation()
        if self._worker is not None and self._worker.pending:
            self._log_results(self._worker.ready())
        return True

    def _on_training_end(self) -> None:
        if self._worker is None:
            self.evaluate(final=True)
            return
        try:
            self._start_evaluation(final=True)
            self._log_results(self._worker.wait())
            self._worker.close()  # idle now: it exits on the stop message
        finally:
            self.close()

    def close(self) -> None:
        """Stop the background worker at once, if any (its unfinished evaluations are
        dropped); for a ``learn`` that raised."""
        if self._worker is not None:
            self._worker.close(wait=False)
            self._worker = None
        self._submitted.clear()

    def evaluate(self, final: bool = False) -> dict[str, Any]:
        """Run one evaluation now, in this process, log it and append it to ``history``."""
        return self._log(self._episodes(), self.num_timesteps, final)

    def _start_evaluation(self, final: bool = False) -> None:
        if self._worker is None:
            self.evaluate(final)
            return
        weights = {key: value.detach().cpu().numpy().copy()
                   for key, value in self.model.policy.state_dict().items()}
        self._worker.submit(weights)
        self._submitted.append((self.num_timesteps, final))

    def _run_snapshot(self, weights: dict[str, Any]) -> list[dict[str, Any]]:
        """In the worker: the evaluation's records with the model's weights set to
        ``weights``."""
        import torch

        self.model.policy.load_state_dict({key: torch.as_tensor(value)
                                           for key, value in weights.items()})
        return self._episodes()

    def _episodes(self) -> list[dict[str, Any]]:
        """One evaluation's episode records, with the policy's current weights."""
        return policy_episodes(self.eval_env, self.policy, self.n_episodes, self.seed,
                               masked=self.masked)

    def _log_results(self, results: list[list[dict[str, Any]]]) -> None:
        for episodes in results:
            timesteps, final = self._submitted.pop(0)
            self._log(episodes, timesteps, final)

    def _log(self, episodes: list[dict[str, Any]], timesteps: int,
             final: bool) -> dict[str, Any]:
        """Log one evaluation at its agent-step and append it to ``history``."""
        summary = {"timesteps": timesteps, "final": final, **summarize(episodes)}
        scalars = {f"eval/{key}": value for key, value in summary.items()
                   if key not in ("timesteps", "final", "episodes") and value is not None}
        excluded: dict[str, tuple[str, ...]] = dict.fromkeys(scalars, ())
        # The step as a column for the writers that ignore ``step`` (csv, json, stdout).
        scalars["time/total_timesteps"] = timesteps
        excluded["time/total_timesteps"] = ("tensorboard",)
        # Written straight to the logger's outputs at this evaluation's step, so the training
        # values SB3 has recorded but not yet dumped stay for its own dump.
        for output in self.logger.output_formats:
            if self.logger.level != DISABLED and isinstance(output, KVWriter):
                output.write(scalars, excluded, timesteps)
        self.history.append(summary)
        if self.verbose:
            print(f"eval at {timesteps}: return {summary['mean_return']:.2f}, finished "
                  f"{summary['finish_rate']:.2f}, contacts {summary['contacts']}")
        return summary
