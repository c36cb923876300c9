"""The shield inside your own simulator loop: plain double integrators in numpy, no Pymunk.

Three robots (m = 1 kg, no virtual springs: ``spring_constant=0``, ``damping=0``, so the
shield's model is exactly m p'' = u) described by a ``ShieldSetting`` (no Scenario, no
Pymunk) each run a proportional-derivative controller to its own
goal 12 m ahead, on the far side of two posts. Every period the nominal forces go through
``SafetyShield.filter(positions, velocities, u_nominal)``; the loop applies ``u_applied``
(semi-implicit Euler, as the shield's ``safety_margin`` assumes) and checks the distances
itself. Without the shield the robots drive through the posts; with it they pass them, and the
paper's negotiation (``collaborative``) leaves a few steps between the posts uncertified where it
hits its round cap, which the joint modes do not.

    python examples/own_simulator.py
"""

from __future__ import annotations

import numpy as np

from ccbf_env import BarrierParams, FormationModel, SafetyShield, ShieldSetting

DT = 0.01  # s, control period
STEPS = 800  # 8 s
KP, KD = 1.0, 2.0  # the nominal controller's gains [1/s^2], [1/s] (per kg): critically damped


START = np.array([[0.0, 0.0], [0.0, 2.0], [0.0, -2.0]])  # m


def setting() -> ShieldSetting:
    """The model the shield certifies and what the robots must avoid."""
    return ShieldSetting(
        FormationModel.complete(mass=np.ones(3), spring_constant=0.0, rest_length=0.0,
                                damping=0.0, u_max=10.0),  # free double integrators
        # class-K gains [1/s]: with 10 m/s^2 of braking the paper's 10 would let a robot close
        # in too fast to stop (the QP turns infeasible); 5 starts braking early enough
        BarrierParams(alpha0=5.0, alpha1=5.0, alpha2=5.0, tau=0.01, agent_safety_distance=1.0),
        obstacles=[[6.0, 0.3, 1.0], [6.0, -2.4, 1.0]],  # x, y, safety distance [m]
    )


def simulate(world: ShieldSetting, shield: SafetyShield | None) -> dict[str, float]:
    """Run the loop (``shield`` None: apply the nominal forces); returns the closest
    robot-obstacle and robot-robot centre distances [m], the steps the shield corrected and
    left uncertified, and the largest final distance to a goal [m]."""
    mass, u_max = world.model.mass[:, None], world.model.u_max
    goals = START + np.array([12.0, 0.0])
    p, v = START.copy(), np.zeros_like(START)
    closest_obstacle = closest_robot = np.inf
    corrected = uncertified = 0
    for _ in range(STEPS):
        u_nominal = np.clip(mass * (KP * (goals - p) - KD * v), -u_max, u_max)
        u = u_nominal
        if shield is not None:
            out = shield.filter(p, v, u_nominal)
            u = out.u_applied
            corrected += int(np.any(np.abs(out.corrections) > 1e-9))
            uncertified += int(not out.certified)
        v = v + DT * u / mass  # your dynamics: semi-implicit Euler
        p = p + DT * v
        to_obstacles = np.linalg.norm(p[:, None] - world.obstacles[None, :, :2], axis=-1)
        closest_obstacle = min(closest_obstacle, float(to_obstacles.min()))
        between = np.linalg.norm(p[:, None] - p[None], axis=-1) + 1e9 * np.eye(len(p))
        closest_robot = min(closest_robot, float(between.min()))
    return {"closest_obstacle": closest_obstacle, "closest_robot": closest_robot,
            "corrected_steps": corrected, "uncertified_steps": uncertified,
            "final_error": float(np.abs(goals - p).max())}


def main() -> None:
    world = setting()
    r = float(world.obstacles[:, 2].min())
    for label, shield in (("no shield", None),
                          ("collaborative", SafetyShield(world, mode="collaborative")),
                          ("centralized", SafetyShield(world, mode="centralized")),
                          ("distributed", SafetyShield(world, mode="distributed"))):
        m = simulate(world, shield)
        d = world.barrier.agent_safety_distance
        print(f"{label:>13}: closest obstacle {m['closest_obstacle']:.3f} m (safety distance "
              f"{r:g} m), closest robots {m['closest_robot']:.3f} m (safety distance {d:g} m); "
              f"{m['corrected_steps']} steps corrected, {m['uncertified_steps']} uncertified; "
              f"goals missed by {m['final_error']:.2f} m")


if __name__ == "__main__":
    main()
