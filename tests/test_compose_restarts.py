"""What a restarted container of compose.yaml leaves on the Zenoh router: no half-open session.

compose runs every nullguard service as a Zenoh client of one router, under `init: true` (an
init process forwards `docker stop`'s SIGTERM; test_compose checks the clean exit on it).
Here, with a real router process on loopback and the services' own session code:

- a client killed without a chance to close its session (`kill -9`, a crash, the OOM killer,
  `docker kill`) is gone from the router at once: the kernel closes its TCP connection, and
  its liveliness token (the detector's "monitored" token) disappears within a second;
- when the router's container restarts, the clients reconnect by themselves and data flows
  again, so no service is left running on a dead session.
"""

from __future__ import annotations

import subprocess
import sys
import time

from detector.settings import Settings, endpoint
from detector.transport import Keys, alive, open_session
from server.ports import free_port
from server.testing import wait_until

ROUTER = """
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
print("up", flush=True)
sys.stdin.read()  # until the test closes stdin (or kills it)
s.close()
"""


def _router(ep: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", ROUTER, ep], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    return proc


def _stop(proc: subprocess.Popen) -> None:
    proc.kill()
    proc.wait()


def test_killed_client_leaves_no_session_and_clients_survive_a_router_restart():
    ep = endpoint(free_port())
    client = Settings(zenoh_mode="client", zenoh_connect=ep)
    router = _router(ep)
    observer = open_session(client)  # what the dashboard's session would see
    token = Keys(client.prefix).service("detector")
    detector = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "detect", "--zenoh-mode", "client",
         "--zenoh-connect", ep], stderr=subprocess.DEVNULL)
    got: list[float] = []
    try:
        wait_until(lambda: alive(observer, token), 60, 0.2)
        detector.kill()  # no SIGTERM, no session close
        t0 = time.monotonic()
        detector.wait()
        wait_until(lambda: not alive(observer, token, timeout=0.2), 2.0, 0.05)
        assert time.monotonic() - t0 < 2.0

        # the router restarts (its container's `restart: unless-stopped`)
        sub = observer.declare_subscriber("nullguard/test/ping", lambda s: got.append(1))
        publisher = open_session(client)
        pub = publisher.declare_publisher("nullguard/test/ping")
        wait_until(lambda: pub.put("1") or bool(got), 10, 0.05)
        _stop(router)
        router = _router(ep)
        got.clear()
        wait_until(lambda: pub.put("1") or bool(got), 15, 0.05)  # both clients reconnected
        pub.undeclare()
        sub.undeclare()
        publisher.close()
    finally:
        if detector.poll() is None:
            _stop(detector)
        observer.close()
        _stop(router)
