import pytest

from shared import keys
from shared.service import wait_for
from tests.router.helpers import RouterProc, make_certs


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    return make_certs(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def router(tmp_path_factory, certs):
    r = RouterProc(tmp_path_factory.mktemp("router"), certs)
    try:
        from tests.router.helpers import robot_client

        assert r.wait_listening(), r.text()
        with robot_client(r) as bus:
            assert wait_for(lambda: bus.alive(keys.alive("r1", "router", "0"), 0.5), 15), r.text()
        yield r
    finally:
        r.stop()


@pytest.fixture
def robot(router):
    """A robot-side session: a client of the router over plain tcp, as the services are."""
    from tests.router.helpers import robot_client

    with robot_client(router) as bus:
        yield bus
