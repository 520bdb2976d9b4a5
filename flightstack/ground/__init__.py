"""What runs at the ground station, never on a drone: the demo's orchestration, process supervision, the
mission-control side of the swarm's links, and reports. It uses the drone side; it finds a simulator backend
by registration (`flightstack.ground.backends`), never by importing one."""
