"""[can] beyond SocketCAN: backend options passed through, the adapter's own time stamps mapped
onto the run's clock, bus state where the backend has it and frame silence where it does not."""

from __future__ import annotations

import can
import pytest

from testbed.config import default_config, with_overrides
from testbed.drivers.bus import CanBus, VirtualClock
from testbed.drivers.stamps import StampMap


def test_backend_options_reach_python_can(monkeypatch):
    seen = {}
    real = can.Bus

    def fake_bus(**kw):
        seen.update(kw)
        return real(interface="virtual", channel="opts-test")

    monkeypatch.setattr(can, "Bus", fake_bus)
    cfg = with_overrides(default_config(), can={"interface": "pcan", "channel": "PCAN_USBBUS1",
                                                "options": {"fd": True, "data_bitrate": 2000000, "sjw": 1,
                                                            "receive_own_messages": False}})
    bus = CanBus.from_config(cfg, VirtualClock(), use_notifier=False)
    bus.close()
    assert seen == {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 1000000, "fd": True,
                    "data_bitrate": 2000000, "sjw": 1, "receive_own_messages": False}


def test_adapter_stamps_keep_their_spacing_on_the_run_clock():
    m = StampMap(window=1.0)
    # adapter clock 5000 s ahead; arrivals late by 0.3-2 ms of transfer and scheduling
    out = [m.map(arrival, stamp) for arrival, stamp in
           [(10.0020, 5010.0000), (10.0013, 5010.0010), (10.0031, 5010.0020), (10.0034, 5010.0030)]]
    assert out[1:] == pytest.approx([10.0013, 10.0023, 10.0033], abs=1e-9)  # offset of the fastest frame
    # a drift of the adapter's clock is followed once the old minimum leaves the window
    assert m.map(12.0, 5011.9990) == pytest.approx(12.0)


def test_without_bus_state_the_bus_falls_back_to_frame_silence():
    clock = VirtualClock()
    bus = CanBus(can.Bus(interface="virtual", channel="silence-test"), 1_000_000, clock, use_notifier=True,
                 silence_limit=0.1)
    peer = can.Bus(interface="virtual", channel="silence-test")
    try:
        assert bus.health().state_source == "error frames, silence"  # the virtual bus has no state
        peer.send(can.Message(arbitration_id=0x123, data=[1], is_extended_id=False))
        import time

        deadline = time.monotonic() + 5.0
        while not bus.receive() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert not bus.health().silent
        clock.t = 0.5
        bus.receive()
        h = bus.health()
        assert h.silent and h.silent_for == pytest.approx(0.5)
    finally:
        peer.shutdown()
        bus.close()
