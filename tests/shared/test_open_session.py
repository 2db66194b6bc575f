"""A client waits for its router whether its mode comes from CABBAGE_ZENOH_MODE or from the Zenoh
config file it is given (deploy/zenoh/client.json5 is a client)."""

from __future__ import annotations

import logging
import threading
import time

import pytest
import zenoh

from shared.bus import NoRouterError, open_session
from shared.settings import ServiceSettings
from shared.testing import free_port


def _client_file(tmp_path, port: int) -> str:
    path = tmp_path / "client.json5"
    path.write_text(f'{{ mode: "client", connect: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},\n'
                    '  scouting: { multicast: { enabled: false } } }\n')
    return str(path)


def test_a_client_from_a_config_file_retries_until_its_timeout_and_names_the_router(tmp_path, caplog):
    port = free_port()
    # CABBAGE_ZENOH_MODE keeps its default (peer): the file's mode is the session's
    st = ServiceSettings(zenoh_config=_client_file(tmp_path, port), zenoh_open_timeout_s=1.5)
    assert st.zenoh_mode == "peer"
    t0 = time.monotonic()
    with caplog.at_level(logging.INFO, logger="cabbage.bus"), pytest.raises(NoRouterError):
        open_session(st)
    assert time.monotonic() - t0 >= 1.4
    retries = [r.getMessage() for r in caplog.records if "retrying" in r.getMessage()]
    assert len(retries) >= 3 and f"tcp/127.0.0.1:{port}" in retries[0] and "client.json5" in retries[0]


def test_a_client_from_a_config_file_opens_once_its_router_comes_up(tmp_path):
    port = free_port()
    st = ServiceSettings(zenoh_config=_client_file(tmp_path, port), zenoh_open_timeout_s=20)
    routers = []

    def start_router():
        time.sleep(1.0)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        routers.append(zenoh.open(conf))

    th = threading.Thread(target=start_router)
    th.start()
    try:
        session = open_session(st)
        try:
            assert str(session.info.zid())
        finally:
            session.close()
    finally:
        th.join()
        for r in routers:
            r.close()
