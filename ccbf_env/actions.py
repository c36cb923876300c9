"""Actions in, checked: the errors that name the formation, the agent and what is wrong with its
action, before anything is simulated."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ccbf_env.errors import ActionError
from ccbf_env.scenarios import real_array

FloatArray = NDArray[np.float64]


RowNames = Callable[[int], tuple[str, list[str]]]
"""Row k of an action array -> the prefix naming its formation or env copy (``"formation 3, "``)
and the agents whose (2,) actions fill that row, in order."""


def diagnose_actions(actions: dict[str, Any], agents: list[str], where: str = "") -> None:
    """Raise the ActionError naming the first of ``agents`` whose action in ``actions`` is not
    a finite (2,) array of real numbers (:func:`~ccbf_env.scenarios.real_array`: no string
    or complex number); ``where`` prefixes the message (``"env copy 3, "``)."""
    for agent in agents:
        try:
            action = real_array(actions[agent])
        except (TypeError, ValueError) as exc:
            raise ActionError(f"{where}{agent}: action must be numeric, got "
                              f"{actions[agent]!r}") from exc
        if action.shape != (2,):
            raise ActionError(f"{where}{agent}: action must have shape (2,), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ActionError(f"{where}{agent}: action contains NaN or inf: {action}")


def stacked_actions(actions: dict[str, Any], agents: list[str], where: str = "") -> FloatArray:
    """The (len(agents), 2) float64 actions of ``agents`` (each a key of ``actions``); the
    ActionError of :func:`diagnose_actions` if one is not a (2,) array of real numbers.
    Finiteness is left to :meth:`FormationBatch.checked_actions`."""
    try:  # the common case in one array operation; diagnose per agent otherwise
        stacked = real_array([actions[agent] for agent in agents])
    except (TypeError, ValueError):
        stacked = None
    if stacked is None or stacked.shape != (len(agents), 2):
        diagnose_actions(actions, agents, where)
        raise ActionError(f"{where}actions must stack to ({len(agents)}, 2) values")
    return stacked


def action_array(actions: Any, shape: tuple[int, ...], axes: str, names: RowNames,
                 ) -> FloatArray:
    """``actions`` as a new float64 array of ``shape``; an ActionError says what was wrong: the
    formation (or copy) and agent of an entry that is not a real number (``names``), else the
    shape (``axes`` names the dimensions in the message). Finiteness is left to
    :meth:`FormationBatch.checked_actions`, which knows the formations being reset."""
    try:
        array = real_array(actions)
    except (TypeError, ValueError) as exc:
        _diagnose_rows(actions, shape, names)
        raise ActionError(f"actions must be numeric, got {actions!r}") from exc
    if array.shape != shape:
        raise ActionError(f"actions must have shape {shape} ({axes}), got {array.shape}")
    return array


def _diagnose_rows(actions: Any, shape: tuple[int, ...], names: RowNames) -> None:
    """Raise :func:`diagnose_actions`'s ActionError for the first row of ``actions`` holding an
    entry that is not a real number; nothing if ``actions`` is ragged or not of ``shape``
    (no row to name)."""
    try:
        rows = np.asarray(actions, dtype=object)  # each entry as given: "1" stays a string
    except ValueError:
        return
    if rows.shape != shape:
        return
    for k, row in enumerate(rows.reshape(shape[0], -1, 2).tolist()):
        try:
            real_array(row)
        except (TypeError, ValueError):  # this row alone: a NaN elsewhere may be ignored (reset)
            where, agents = names(k)
            diagnose_actions(dict(zip(agents, row, strict=True)), agents, where)
