"""An unusable recorder folder is a clear start-up error, never a crash in flight."""

import pytest

from bridge.flight.config import ConfigError, load_config
from bridge.flight.service import FlightService


def test_unwritable_recorder_directory_refuses_to_start(tmp_path):
    # /proc/sys is not writable even for root; a file in place of a folder is another case.
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    for bad in ("/proc/sys/spider-hil-flights", str(blocker / "flights")):
        cfg = load_config(None, overrides={"recorder": {"directory": bad}}, env={})
        svc = FlightService(cfg)
        with pytest.raises(ConfigError, match=r"recorder\.directory: cannot write"):
            svc.start(timeout_s=0.5)
        svc.stop()
