"""The ``Backend`` protocol is complete: every backend the registry makes, and the test
doubles built on :class:`BackendBase`, have every member the loop, the service and the API
server use (they call them directly; nothing is probed with ``getattr``)."""

from __future__ import annotations

import math

import pytest

from bridge.backends import Backend, BackendBase, BackendError, create_backend

URIS = ["sim+udp://127.0.0.1:14560", "sim+udp://127.0.0.1:14560?lockstep=1",
        "spider+udp://127.0.0.1:14570?unsigned=1"]


@pytest.mark.parametrize("uri", URIS)
def test_every_registered_backend_is_a_complete_backend(uri):
    b = create_backend(uri)  # constructed, not opened
    assert isinstance(b, Backend) and isinstance(b, BackendBase)
    assert b.pop_notices() == [] and isinstance(b.run_id, int)


def test_the_base_class_defaults_mean_none_of_it():
    class Bare(BackendBase):
        uri = "bare://"

        def open(self, timeout_s=5.0): ...
        def poll(self): ...
        def wait(self, timeout_s): ...
        def send(self, t_s, u_omega_sq, armed): ...
        def make_estimator(self, airframe=None): ...
        def health(self): ...

    b = Bare()
    assert isinstance(b, Backend)
    assert (b.run_id, b.vehicle, b.mocap_input, b.link_id) == (0, None, False, 0)
    assert b.watchdog_s == math.inf and b.retransmit_s == math.inf
    assert b.arm_allowed() == (True, "") and b.vehicle_cut() is None
    assert b.kill_now() is False and b.pop_notices() == [] and b.readable_fd() is None
    assert b.link_counters() == {} and b.link_stats() == {}
    assert b.control_status() is None and b.battery() is None
    b.loop_started()
    b.share_cpu_with_plant()
    with pytest.raises(BackendError):
        b.reset()
    with pytest.raises(BackendError):
        b.feed_mocap(0.0, (0, 0, 0), (1, 0, 0, 0))
    with b:
        pass
