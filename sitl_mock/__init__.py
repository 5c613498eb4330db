"""sitl_mock: a simulated PX4 quadrotor over MAVLink 2 (issue 4).

physics (paper eq. 1-2, RK4) -> controller (PX4-like cascade) -> commander (modes,
offboard rules, failsafe) -> vehicle (PX4's MAVLink behaviour on UDP); `lfc sitl` runs it
(cli), `bench.run()` measures it. It never imports `companion`: it stands in for the world.
"""
