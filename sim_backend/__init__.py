"""The software plant: the nonlinear Rolling Spider over MAVLink/UDP (``spider-hil plant``).

- :mod:`sim_backend.physics` — scalar fast path of :func:`spider_hil.model.plant_step`;
- :mod:`sim_backend.sensors` — the sensors profile (IMU, ultrasound, optical flow; docs/drone.md);
- :mod:`sim_backend.plant` — :class:`~sim_backend.plant.Plant`, lockstep and real time;
- :mod:`sim_backend.cli` — the ``plant`` and ``netem`` verbs;
- :mod:`sim_backend.driver` — a minimal lockstep client (tests, benchmarks);
- :mod:`sim_backend.testing` — run the plant as a subprocess (``PlantProcess``).

The wire protocol is ``docs/protocol.md``.
"""
