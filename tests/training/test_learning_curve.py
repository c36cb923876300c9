"""``learning_curve.png``'s data (not its pixels): one point per agent-step at which episodes
ended, and a figure that says when none has ended. No torch or SB3 needed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from training.outputs import CURVE_WINDOW, episode_curve, plot_learning_curves

pytest.importorskip("matplotlib")

NO_EPISODE = "no training episode ended"


def _episode(step: int, value: float, contacts: int = 0,
             finished: bool = False) -> dict[str, Any]:
    return {"timesteps": step, "return": value, "intervention_rate": value / 100,
            "contacts": contacts, "finished": finished}


def _line(ax: Any, label_start: str) -> np.ndarray:
    (line,) = [line for line in ax.lines if line.get_label().startswith(label_start)]
    return np.asarray(line.get_xydata())


def _plot(tmp_path: Path, episodes: list[dict[str, Any]]) -> Any:
    history = [{"timesteps": 20_000, "mean_return": 2.5, "finish_rate": 0.0},
               {"timesteps": 30_720, "mean_return": 4.0, "finish_rate": 0.5}]
    return plot_learning_curves({"collaborative": {"episodes": episodes, "eval": history}},
                                tmp_path / "learning_curve.png")


def test_episodes_ending_at_one_step_are_one_point(tmp_path: Path) -> None:
    # 32 env copies of a 300-period, 3-robot episode all end at agent-step 300 x 32 x 3
    returns = np.linspace(-4.0, -1.0, 32)
    episodes = [_episode(28_800, r, contacts=k % 2, finished=k < 8)
                for k, r in enumerate(returns)]
    fig = _plot(tmp_path, episodes)
    ret, finish, contacts, interventions = fig.axes
    np.testing.assert_allclose(_line(ret, "collaborative: training,"), [[28_800, returns.mean()]])
    # 8 of the 32 episodes reached the goal; the evaluations' finish rates beside them
    np.testing.assert_allclose(_line(finish, "collaborative: training"), [[28_800, 0.25]])
    np.testing.assert_allclose(_line(finish, "collaborative: evaluation"),
                               [[20_000, 0.0], [30_720, 0.5]])
    np.testing.assert_allclose(_line(interventions, "collaborative"),
                               [[28_800, returns.mean() / 100]])
    np.testing.assert_allclose(_line(contacts, "collaborative"), [[0, 0], [28_800, 16]])
    dots = ret.collections[0].get_offsets()  # every episode is still a dot
    assert len(dots) == 32 and set(np.asarray(dots)[:, 0]) == {28_800}
    assert not any(NO_EPISODE in t.get_text() for ax in fig.axes for t in ax.texts)
    assert (tmp_path / "learning_curve.png").is_file()


def test_the_mean_takes_whole_steps_of_at_least_the_window() -> None:
    assert CURVE_WINDOW == 10
    # one episode per step: the moving average of the last 10 episodes, from the 10th on
    single = [_episode(100 * (k + 1), float(k)) for k in range(12)]
    steps, values = episode_curve(single, "return")
    np.testing.assert_array_equal(steps, [1000, 1100, 1200])
    np.testing.assert_allclose(values, [4.5, 5.5, 6.5])
    # three episodes per step: no point before 10 have ended, then all 12 of the 4 steps
    tied = [_episode(100 * (k // 3 + 1), float(k)) for k in range(12)]
    steps, values = episode_curve(tied, "return")
    np.testing.assert_array_equal(steps, [400])
    np.testing.assert_allclose(values, [5.5])
    steps, totals = episode_curve(tied, "return", window=None)
    np.testing.assert_array_equal(steps, [100, 200, 300, 400])
    np.testing.assert_allclose(totals, [3, 15, 36, 66])
    # out of order records are sorted by their end step
    steps, values = episode_curve(single[::-1], "return")
    np.testing.assert_allclose(values, [4.5, 5.5, 6.5])


def test_a_run_without_an_ended_episode_says_so(tmp_path: Path) -> None:
    fig = _plot(tmp_path, [])
    for ax in fig.axes:
        assert any(t.get_text().startswith(NO_EPISODE) and "30,720 agent-steps" in t.get_text()
                   for t in ax.texts)
    ret, finish, contacts, interventions = fig.axes
    assert [line.get_label() for line in ret.lines] == ["collaborative: evaluation"]
    assert [line.get_label() for line in finish.lines] == ["collaborative: evaluation"]
    assert not contacts.lines and not interventions.lines and not ret.collections
    for ax in fig.axes:
        assert ax.get_xlabel() == "agent-steps trained" and ax.get_ylabel()
