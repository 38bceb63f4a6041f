"""The secure Zenoh profile on loopback: mutual TLS with the run's own CA, and access
control at the router. Certificates are made by the test (openssl)."""

from __future__ import annotations

import shutil
import threading
import time

import pytest

from agents.bus import BusConfig, ZenohBus, free_port
from agents.security import access_control, make_pki, tls_extra

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    make_pki(d, ["router", "sim", "shaper", "f1", "f2"])
    rogue = tmp_path_factory.mktemp("rogue")
    make_pki(rogue, ["f1"], ca_name="someone-else")
    return d, rogue


@pytest.fixture()
def router(pki):
    d, _ = pki
    ep = f"tls/127.0.0.1:{free_port()}"
    extra = {**tls_extra(d, "router", listen=True), "access_control": access_control(2)}
    bus = ZenohBus(BusConfig(mode="router", listen=(ep,), extra=extra))
    yield ep
    bus.close()


def _client(ep, pki_dir, name):
    return ZenohBus(BusConfig(mode="client", connect=(ep,), extra=tls_extra(pki_dir, name,
                                                                           listen=False)))


class Got:
    def __init__(self):
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, key, payload):
        with self.lock:
            self.keys.append(key)


def _fire(bus, keys, n=20):
    for _ in range(n):
        for k in keys:
            bus.put(k, b"x")
        time.sleep(0.02)
    time.sleep(0.4)


def test_an_agent_publishes_only_on_its_own_keys(router, pki):
    d, _ = pki
    with _client(router, d, "f1") as f1, _client(router, d, "f2") as f2:
        got = Got()
        f2.subscribe("rdv/r1/**", got)
        time.sleep(0.5)
        _fire(f1, ["rdv/r1/traj/f1", "rdv/r1/traj/f2", "rdv/r1/truth/f2",
                   "rdv/r1/link/f2/f1/traj", "rdv/r1/input/f1", "rdv/r1/manifest/sim"])
    seen = set(got.keys)
    assert {"rdv/r1/traj/f1", "rdv/r1/input/f1"} <= seen  # its own plan and input pass
    # another agent's plan, the world's truth and manifest, a delivery copy: all refused
    assert not seen & {"rdv/r1/traj/f2", "rdv/r1/truth/f2", "rdv/r1/link/f2/f1/traj",
                       "rdv/r1/manifest/sim"}


def test_the_shaper_only_delivers_and_the_sim_owns_the_world(router, pki):
    d, _ = pki
    with _client(router, d, "shaper") as sh, _client(router, d, "sim") as sim, \
            _client(router, d, "f2") as f2:
        got = Got()
        f2.subscribe("rdv/r1/**", got)
        time.sleep(0.5)
        _fire(sh, ["rdv/r1/link/f2/f1/traj", "rdv/r1/traj/f1", "rdv/r1/truth/f2"])
        _fire(sim, ["rdv/r1/truth/f2", "rdv/r1/manifest/sim", "rdv/r1/traj/f1"])
    seen = set(got.keys)
    assert {"rdv/r1/link/f2/f1/traj", "rdv/r1/truth/f2", "rdv/r1/manifest/sim"} <= seen
    assert "rdv/r1/traj/f1" not in seen


def test_a_peer_without_a_valid_certificate_cannot_connect(router, pki):
    _, rogue = pki
    with pytest.raises(Exception, match="connect"):
        ZenohBus(BusConfig(mode="client", connect=(router,)))  # no certificate
    with pytest.raises(Exception, match="connect"):
        _client(router, rogue, "f1")  # a certificate from another CA, same name
