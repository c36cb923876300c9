"""The parameter groups the safety mathematics takes (docs/math.md §1, §4.2).

``cbf/`` never sees a :class:`ccbf_env.scenarios.Scenario`: it takes a :class:`FormationModel`
(the coupled dynamics and the force bound), :class:`BarrierParams` (the barrier chain and what
each robot senses), the obstacles as an (M, 3) array and a
:class:`ccbf_env.cbf.config.ShieldConfig` (the algorithm's switches). A ``Scenario`` composes the
first two (``scenario.model``, ``scenario.barrier``) with the world and the task; a user with
another simulator builds them directly:

>>> import numpy as np
>>> model = FormationModel.complete(mass=[0.5, 0.5], spring_constant=10.0, rest_length=2.0,
...                                 damping=1.0, u_max=15.0)
>>> model.n_agents, float(model.stiffness[0, 1]), float(model.rest_lengths[0, 0])
(2, 10.0, 0.0)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ccbf_env.errors import ConfigError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class FormationModel:
    """The virtual mass-spring formation (docs/math.md §4.2) and its force bound.

    Attributes
    ----------
    mass : (N,) robot masses [kg].
    damping : (N,) damping coefficient b_i of each robot [N s/m].
    graph : (N, N) symmetric boolean adjacency (springs and communication links).
    stiffness : (N, N) spring constants k_ij on edges, 0 elsewhere [N/m].
    rest_lengths : (N, N) rest lengths R_ij on edges, 0 elsewhere [m].
    u_max : force bound per axis of every robot's command [N].
    """

    mass: FloatArray
    damping: FloatArray
    graph: NDArray[np.bool_]
    stiffness: FloatArray
    rest_lengths: FloatArray
    u_max: float

    @property
    def n_agents(self) -> int:
        return int(self.mass.shape[0])

    @classmethod
    def complete(cls, mass: ArrayLike, spring_constant: float, rest_length: float,
                 damping: float, u_max: float) -> FormationModel:
        """Every pair of robots linked by the same spring; ``damping`` is each robot's b_i."""
        m = np.asarray(mass, dtype=np.float64)
        n = m.shape[0]
        graph = ~np.eye(n, dtype=bool)
        return cls(m, np.full(n, float(damping)), graph, np.where(graph, spring_constant, 0.0),
                   np.where(graph, rest_length, 0.0), float(u_max))


@dataclass(frozen=True)
class BarrierParams:
    """The high-order barrier chain and the sensing model (docs/math.md §4.3, §4.4, §8.5).

    Attributes
    ----------
    alpha0, alpha1, alpha2 : linear class-K gains of the chain [1/s].
    tau : look-ahead of the neighbour velocity-to-acceleration channel [s].
    agent_safety_distance : required centre distance between two robots [m].
    sensing_radius : robots see obstacles and robots within this distance [m] (None: all).
    control_period : the period over which a command is held [s] (None: ``tau``). An object
        can first be sensed up to one period's travel inside the sensing radius; the sensing
        speed rows keep that as room (docs/math.md §11.5).
    """

    alpha0: float
    alpha1: float
    alpha2: float
    tau: float
    agent_safety_distance: float
    sensing_radius: float | None = None
    control_period: float | None = None

    @property
    def period(self) -> float:
        """The control period [s]: ``control_period``, else ``tau``."""
        return self.tau if self.control_period is None else self.control_period


class FormationSetting(Protocol):
    """What the shield needs: a model, barrier parameters and the (M, 3) obstacles
    (x, y, safety radius). :class:`ccbf_env.scenarios.Scenario` is one; so is
    :class:`ShieldSetting`."""

    @property
    def model(self) -> FormationModel: ...

    @property
    def barrier(self) -> BarrierParams: ...

    @property
    def obstacles(self) -> FloatArray: ...


@dataclass(frozen=True, eq=False)
class ShieldSetting:
    """A :class:`FormationSetting` for a simulator of your own (no Scenario needed)."""

    model: FormationModel
    barrier: BarrierParams
    obstacles: Any = None

    def __post_init__(self) -> None:
        m = self.model
        n = m.n_agents
        obstacles = np.zeros((0, 3)) if self.obstacles is None else np.asarray(
            self.obstacles, dtype=np.float64)
        shapes = {"mass": (m.mass, (n,)), "damping": (m.damping, (n,)),
                  "graph": (m.graph, (n, n)), "stiffness": (m.stiffness, (n, n)),
                  "rest_lengths": (m.rest_lengths, (n, n))}
        for name, (value, shape) in shapes.items():
            if np.shape(value) != shape:
                raise ConfigError(f"model.{name} must have shape {shape}, got {np.shape(value)}")
        if obstacles.ndim != 2 or obstacles.shape[1] != 3:
            raise ConfigError(f"obstacles must be an (M, 3) array of (x, y, radius), got shape "
                              f"{obstacles.shape}")
        numbers = {"model.mass": m.mass, "model.damping": m.damping, "obstacles": obstacles,
                   "model.stiffness": m.stiffness, "model.rest_lengths": m.rest_lengths}
        for name, value in numbers.items():
            if not np.all(np.isfinite(value)):
                raise ConfigError(f"{name} must be finite")
        if not (np.all(m.mass > 0) and m.u_max > 0):
            raise ConfigError("model.mass and model.u_max must be > 0")
        if not np.array_equal(m.graph, np.asarray(m.graph).T):
            raise ConfigError("model.graph must be symmetric (springs and links are two-way)")
        b = self.barrier
        positive = {"alpha0": b.alpha0, "alpha1": b.alpha1, "alpha2": b.alpha2, "tau": b.tau,
                    "agent_safety_distance": b.agent_safety_distance,
                    "sensing_radius": 1.0 if b.sensing_radius is None else b.sensing_radius,
                    "control_period": b.period}
        for name, value in positive.items():
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ConfigError(f"barrier.{name} must be a finite number > 0, got {value!r}")
        object.__setattr__(self, "obstacles", obstacles)
