"""Train, then evaluate: a tiny PPO run through the shield, then the model under two shields.

Needs the ``train`` extra (torch, stable-baselines3). The budget (3 rollouts of 256 control
periods x 2 env copies x 3 robots = 4,608 agent-steps) only shows the plumbing, it learns
little: for a real run see ``ccbf train`` and docs/training.md. The trained model is then
evaluated, as ``ccbf eval --policies sb3:path=MODEL,goal_seeking`` would, beside the
hand-written goal-seeking leader, on S-TOW-HELP with no shield and with the collaborative one.

    python examples/train_then_evaluate.py [OUT]    # OUT: output folder (default: a temporary one)
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from ccbf_env.errors import missing_dependency
from evaluation.evaluate import evaluate, expand, parse_list
from training.config import TrainConfig

try:
    from training.train import train
except ImportError as exc:  # name the install command, as the library does
    raise missing_dependency(f"examples/train_then_evaluate.py needs torch and "
                             f"stable-baselines3 ({exc.name} is missing)", "train") from exc


def main(out: Path) -> None:
    config = TrainConfig(scenario="tow_help", shield="collaborative", timesteps=4608, n_envs=2,
                         max_cycles=300, eval_freq=0, eval_episodes=1, checkpoint_freq=0,
                         progress_bar=False, ppo={"n_steps": 256})
    metrics = train(config, out / "train")
    print(f"trained {metrics['timesteps']} agent-steps ({metrics['episodes']} episodes) in "
          f"{metrics['wall_s']:.1f} s; contacts during training: "
          f"{metrics['contacts_during_training']}")
    model = out / "train" / "model.zip"
    jobs = expand([(parse_list("tow_help", "scenarios"), parse_list("none,collaborative",
                                                                    "shields"),
                    parse_list(f"sb3:path={model},goal_seeking", "policies"))], seeds=2)
    results = evaluate(jobs, out / "eval", progress=False, plots=False)
    for group in results["groups"]:
        policy = "trained PPO" if group["policy"].startswith("sb3") else group["policy"]
        print(f"{policy:>12} under {group['shield']:>13}: safe {group['safe_rate']:.0%}, "
              f"finished {group['finish_rate']:.0%}, success {group['success_rate']:.0%}, "
              f"mean correction {group['intervention_mean']:.2f} N")
    print(f"wrote the model, learning_curve.png and results.json under {out}")


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(Path(sys.argv[1]))
    else:
        with tempfile.TemporaryDirectory() as folder:
            main(Path(folder))
