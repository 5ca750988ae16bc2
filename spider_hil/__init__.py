"""spider-hil core: the Rolling Spider model, LQR tracking design, yaw gain schedules,
controller, reference trajectories and offline simulator.

Pure computation: this package imports no sockets, no Zenoh and no MAVLink. The service
(:mod:`bridge`) and the software plant (:mod:`sim_backend`) wrap it.
"""

from .airframe import ROLLING_SPIDER, Airframe
from .conventions import SAMPLE_TIME_S, Input, Output, State

__version__ = "0.1.0"
__all__ = ["Airframe", "ROLLING_SPIDER", "State", "Input", "Output", "SAMPLE_TIME_S",
           "__version__"]
