"""The secure Zenoh profile on loopback: mutual TLS with the run's own CA, and access
control at the router. Certificates are made by the test (openssl)."""

from __future__ import annotations

import shutil
import threading
import time

import pytest

from agents.bus import BusConfig, ZenohBus, free_port
from agents.runtime.security import access_control, make_pki, tls_extra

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
                   "rdv/r1/link/f2/f1/traj", "rdv/r1/input/f1", "rdv/r1/manifest/sim",
                   "rdv/r1/meas/f2"])
    seen = set(got.keys)
    assert {"rdv/r1/traj/f1", "rdv/r1/input/f1"} <= seen  # its own plan and input pass
    # another agent's plan, the world's truth, measurements and manifest, a delivery copy:
    # all refused
    assert not seen & {"rdv/r1/traj/f2", "rdv/r1/truth/f2", "rdv/r1/link/f2/f1/traj",
                       "rdv/r1/manifest/sim", "rdv/r1/meas/f2"}


def test_the_shaper_only_delivers_and_the_sim_owns_the_world(router, pki):
    d, _ = pki
    with _client(router, d, "shaper") as sh, _client(router, d, "sim") as sim, \
            _client(router, d, "f2") as f2:
        got = Got()
        f2.subscribe("rdv/r1/**", got)
        time.sleep(0.5)
        _fire(sh, ["rdv/r1/link/f2/f1/traj", "rdv/r1/traj/f1", "rdv/r1/truth/f2"])
        _fire(sim, ["rdv/r1/truth/f2", "rdv/r1/manifest/sim", "rdv/r1/traj/f1",
                    "rdv/r1/meas/f2", "rdv/r1/meas/f2/leader"])
    seen = set(got.keys)
    assert {"rdv/r1/link/f2/f1/traj", "rdv/r1/truth/f2", "rdv/r1/manifest/sim",
            "rdv/r1/meas/f2"} <= seen
    # not even the sim beyond the world's keys (the schema-2 meas/<observer>/<target> too)
    assert not seen & {"rdv/r1/traj/f1", "rdv/r1/meas/f2/leader"}


def test_a_peer_without_a_valid_certificate_cannot_connect(router, pki):
    _, rogue = pki
    with pytest.raises(Exception, match="connect"):
        ZenohBus(BusConfig(mode="client", connect=(router,)))  # no certificate
    with pytest.raises(Exception, match="connect"):
        _client(router, rogue, "f1")  # a certificate from another CA, same name


def test_rdv_pki_and_a_secure_rdv_router_for_a_fleet_on_several_machines(tmp_path):
    """`rdv pki` makes a fleet's certificates; `rdv router --pki` (its own process, as on a
    ground station) enforces mTLS and the fleet's access control for clients elsewhere."""
    import os
    import signal
    import subprocess
    import sys

    d = tmp_path / "pki"
    rc = subprocess.run([sys.executable, "-m", "sim.cli", "pki", str(d), "--followers", "2"],
                        capture_output=True, text=True, timeout=120)
    assert rc.returncode == 0, rc.stderr
    assert {"router.pem", "sim.pem", "f1.key", "operator.pem"} <= {p.name for p in d.iterdir()}
    ep = f"tls/127.0.0.1:{free_port()}"
    refused = subprocess.run([sys.executable, "-m", "sim.cli", "router", "--listen",
                              ep.replace("tls/", "tcp/"), "--pki", str(d)],
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0 and "tls/" in refused.stderr
    router = subprocess.Popen([sys.executable, "-m", "sim.cli", "router", "--listen", ep,
                               "--pki", str(d), "--followers", "2", "--run-id", "r9"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        f1 = f2 = None
        end = time.monotonic() + 60
        while f1 is None and time.monotonic() < end and router.poll() is None:
            try:
                f1 = _client(ep, d, "f1")
            except Exception:
                time.sleep(0.2)
        assert f1 is not None, "could not connect to the router"
        f2 = _client(ep, d, "f2")
        with f1, f2:
            got = Got()
            f2.subscribe("rdv/r9/**", got)
            time.sleep(0.5)
            _fire(f1, ["rdv/r9/traj/f1", "rdv/r9/traj/f2", "rdv/r9/clock"])
        assert "rdv/r9/traj/f1" in got.keys
        assert not {"rdv/r9/traj/f2", "rdv/r9/clock"} & set(got.keys)
    finally:
        os.killpg(router.pid, signal.SIGTERM)
        router.wait(timeout=10)


def test_kept_messages_are_served_by_their_publisher_only(router, pki):
    """Any process may ask for what another kept (lockstep recovery), and only that process
    may answer: a queryable declared on another's kept key is refused at the router."""
    d, _ = pki
    with _client(router, d, "f1") as f1, _client(router, d, "f2") as f2, \
            _client(router, d, "sim") as sim:
        f1.declare_queryable("rdv/r1/kept/f1", lambda _k, _p: b"f1's own")
        f2.declare_queryable("rdv/r1/kept/f1", lambda _k, _p: b"forged")
        sim.declare_queryable("rdv/r1/kept/sim", lambda _k, _p: b"the world's")
        time.sleep(0.5)
        assert sim.get("rdv/r1/kept/f1", b"?", timeout_s=2.0) == [b"f1's own"]
        assert f2.get("rdv/r1/kept/sim", b"?", timeout_s=2.0) == [b"the world's"]
