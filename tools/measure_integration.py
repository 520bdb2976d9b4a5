"""Which integrator: PyBullet's rigid-body step, or the compiled batched kernel? Measured, not assumed.

PyBullet path (as gym-pybullet-drones does it): per drone per physics step, read the base state, apply
four rotor forces and the yaw torque, then one stepSimulation. Kernel path: `DynamicsModel.step`, which
also runs the whole cascaded controller. Both at 240 Hz, 5 substeps per policy step.

    .venv/bin/python tools/measure_integration.py --json
"""

from __future__ import annotations

import json
import time

import numpy as np
import pybullet as pb

from flightstack.arguments import CommandLineParser, positive_seconds
from flightstack.profile import load_profile
from sim_bullet.dynamics import DynamicsModel


def pybullet_steps_per_s(drones: int, seconds: float) -> float:
    profile = load_profile()
    client = pb.connect(pb.DIRECT)
    pb.setGravity(0, 0, -profile.gravity_m_s2, physicsClientId=client)
    pb.setTimeStep(1 / 240, physicsClientId=client)
    shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=profile.airframe.collision_radius_m, physicsClientId=client)
    bodies = [
        pb.createMultiBody(profile.airframe.mass_kg, shape, basePosition=(i, 0, 1), physicsClientId=client)
        for i in range(drones)
    ]
    thrust = profile.weight_n / 4
    motors = profile.motor_positions_m.tolist()
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for body in bodies:
            pb.getBasePositionAndOrientation(body, physicsClientId=client)
            pb.getBaseVelocity(body, physicsClientId=client)
            for motor in motors:
                pb.applyExternalForce(body, -1, (0, 0, thrust), motor, pb.LINK_FRAME, physicsClientId=client)
            pb.applyExternalTorque(body, -1, (0, 0, 0), pb.LINK_FRAME, physicsClientId=client)
        pb.stepSimulation(physicsClientId=client)
        steps += 1
    rate = steps * drones / (time.perf_counter() - start)
    pb.disconnect(client)
    return rate


def kernel_steps_per_s(drones: int, seconds: float) -> float:
    profile = load_profile()
    model = DynamicsModel(profile, drones, min(drones, 8), 240.0)
    state, control = model.hover_state(np.column_stack([np.arange(drones), np.zeros(drones), np.ones(drones)]))
    setpoint = np.random.default_rng(0).uniform(-1, 1, (drones, 3))
    args = (setpoint, np.zeros(drones), np.full(drones, np.nan), np.ones(drones, bool), np.ones(drones, bool))
    model.step(state, control, 5, *args)
    calls = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        model.step(state, control, 5, *args)
        calls += 1
    return calls * 5 * drones / (time.perf_counter() - start)


def main() -> None:
    parser = CommandLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=positive_seconds, default=3.0, help="how long each integrator runs")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = []
    for drones in (8, 64):
        rows.append(
            {
                "drones": drones,
                "pybullet_drone_steps_per_s": round(pybullet_steps_per_s(drones, args.seconds)),
                "kernel_drone_steps_per_s": round(kernel_steps_per_s(drones, args.seconds)),
            }
        )
    for row in rows:
        row["kernel_speedup"] = round(row["kernel_drone_steps_per_s"] / row["pybullet_drone_steps_per_s"], 1)
    print(json.dumps(rows, indent=2) if args.json else "\n".join(map(str, rows)))


if __name__ == "__main__":
    main()
