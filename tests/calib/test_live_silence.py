"""A live calibration whose key stays silent says what to check: the link, or the publisher."""

import logging

import pytest

from services.calib import live
from services.calib.errors import CalibInputError
from services.calib.intrinsics import Board
from shared import keys
from shared.bus import ZenohBus
from shared.fakebus import FakeBus
from shared.schemas import SyncedFrame
from shared.testing import free_port, peer_settings


def test_nothing_answering_at_the_endpoint_is_named_in_the_error():
    port = free_port()
    with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus, \
            pytest.raises(CalibInputError) as err:
        live.latest_message(bus, keys.frame("r1", "cam0"), SyncedFrame, timeout_s=0.5)
    assert str(err.value).endswith(f"no SyncedFrame within 0.5 s: nothing answers at tcp/127.0.0.1:{port} "
                                   "(CABBAGE_ZENOH_CONNECT)"), err.value


def test_no_endpoint_at_all_is_named():
    with ZenohBus.open(peer_settings()) as bus, pytest.raises(CalibInputError, match="no endpoint to listen through"):
        live.accumulate_cloud(bus, keys.cloud("r1", "lidar0"), seconds=0.1, timeout_s=0.3)


def test_a_silent_image_key_is_logged_while_views_are_collected(caplog, monkeypatch):
    monkeypatch.setattr(live, "NO_DATA_NOTE_S", 0.2)
    caplog.set_level(logging.WARNING, logger="cabbage.calib")
    key = keys.image("r1", "cam9")
    col = live.collect_views(FakeBus(), key, Board.parse("8x6", 0.03), views=1, timeout_s=0.7)
    assert col.frames == 0
    notes = [r.getMessage() for r in caplog.records if r.name == "cabbage.calib"]
    assert len(notes) >= 2, notes  # repeated, not once
    assert notes[0].startswith(f"no image on {key} after 0 s: is the service that publishes it running"), notes
