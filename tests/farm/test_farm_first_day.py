"""The farm's first-day mistakes: an endpoint without its protocol, and the deployed farm file run
where its relative certificate paths find nothing."""

import pytest

from services.farm.service import FarmConfigError, FarmOptions, zenoh_config
from shared.endpoints import ENDPOINT_FORM
from tests.router.helpers import DEPLOY


def test_an_endpoint_without_its_protocol_is_named():
    with pytest.raises(FarmConfigError) as err:
        zenoh_config(FarmOptions(connect=["tls/ok:7448", "robot1.local:7448"]))
    assert str(err.value) == f"--connect robot1.local:7448: not a Zenoh endpoint ({ENDPOINT_FORM}: e.g. " \
                             "tls/robot1.local:7448)"
    with pytest.raises(FarmConfigError, match=r"^--connect tls/robot1.local: not a Zenoh endpoint"):
        zenoh_config(FarmOptions(connect=["tls/robot1.local"]))  # the port left out


def test_the_farm_file_names_the_certificate_it_cannot_find_and_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # deploy/certs/ca.pem is relative: nothing there
    with pytest.raises(FarmConfigError) as err:
        zenoh_config(FarmOptions(config=str(DEPLOY / "zenoh" / "farm.json5")))
    msg = str(err.value)
    assert "transport/link/tls/root_ca_certificate deploy/certs/ca.pem: no such file" in msg, msg
    assert f"seen from {tmp_path}" in msg and "or give --ca" in msg, msg


def test_the_farm_file_passes_where_the_certificates_are(tmp_path, monkeypatch):
    certs = tmp_path / "deploy" / "certs"
    certs.mkdir(parents=True)
    for name in ("ca.pem", "farm.pem", "farm.key"):
        (certs / name).write_text("placeholder: only existence is checked before the session opens\n")
    monkeypatch.chdir(tmp_path)
    assert zenoh_config(FarmOptions(config=str(DEPLOY / "zenoh" / "farm.json5"))) is not None
