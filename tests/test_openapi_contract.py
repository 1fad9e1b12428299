"""The dashboard's OpenAPI document is its exact contract: `schemathesis run --checks all`
against the real server finds no failure.

The server is a real `nullguard serve` (uvicorn on loopback) with a real `nullguard sim
serve` and `nullguard detect` behind it on real Zenoh (server.testing.LiveStack), so the
robot endpoints have a robot (its id `arm0` is the documented example of `robot_id`, and
the stateful phase finds it through GET /api/robots). No 3D view (PUT /api/scene answers
its documented 409) to keep the machine free for the run. The dashboard has a token, so the document declares its security schemes
and schemathesis' ignored_auth check removes and falsifies the token on every control
endpoint; its recordings go to the test's temporary folder.

Not in the contract run: `/ws` (a WebSocket, which OpenAPI cannot describe; its messages
are in server/stream.py and tested in tests/test_server_stream.py) and the page's static
files. The CSV exports are in it (documented as text/csv).

The run is deterministic (--generation-deterministic, fixed seed). A larger run:
NULLGUARD_CONTRACT_EXAMPLES=100 (cases per operation and phase; default 6).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from server.app import DashboardOptions, create_app
from server.testing import LiveStack

TOKEN = "contract-token-for-tests"
CONFIG = Path(__file__).with_name("schemathesis.toml")
EXAMPLES = int(os.environ.get("NULLGUARD_CONTRACT_EXAMPLES", "6"))
pytestmark = pytest.mark.timeout(900)  # ~1 min on a quiet machine; the shared one is slower


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("contract")
    records = tmp / "tmp"
    records.mkdir()
    # the sim at a quarter of real time (250 states/s, 10 summaries/s): the recorder has a
    # quarter of the rows to write, the contract is the same
    with LiveStack(tmp, sim_args=("--rate", "0.25"), viser=False, ready_index=5,
                   serve_env={"NULLGUARD_TOKEN": TOKEN, "TMPDIR": str(records)}) as st:
        # the robot's info (its model) may come after its first index samples on a loaded
        # machine; until then the model endpoints answer their documented 503, which
        # schemathesis' server-error check counts as a failure: start once they answer
        deadline = time.monotonic() + 120
        while httpx.get(f"{st.url}/api/robots/arm0/detectability", timeout=30).status_code != 200:
            assert time.monotonic() < deadline, "the robot's model never reached the dashboard"
            time.sleep(0.5)
        yield st, tmp


def _schemathesis(url: str, report: Path, *args: str) -> dict:
    # one worker: with two threads, hypothesis' lambda descriptions hit CPython 3.11's
    # "AST constructor recursion depth mismatch" (schemathesis reported Runtime Errors)
    argv = [str(Path(sys.executable).with_name("schemathesis")), "--config-file", str(CONFIG),
            "run", f"{url}/openapi.json", "--checks", "all", "--generation-deterministic",
            "--seed", "20261216", "--max-examples", str(EXAMPLES), "--workers", "1",
            "--request-timeout", "60", "--no-color", "--report", "json",
            "--report-json-path", str(report), *args]
    t0 = time.monotonic()
    out = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    assert report.is_file(), out.stdout[-5000:] + out.stderr[-5000:]
    result = json.loads(report.read_text())
    cases = result["test_cases"]
    print(f"schemathesis: {cases['generated']} cases, {cases['unique_failures']} failures, "
          f"{cases['errored']} errored in {time.monotonic() - t0:.1f} s "
          f"(phases: {({k: v['status'] for k, v in result['phases'].items()})})")
    assert out.returncode == 0 and cases["unique_failures"] == 0 and cases["errored"] == 0, (
        out.stdout[-20000:] + out.stderr[-5000:])
    return result


def test_schemathesis_all_checks_pass(stack):
    st, tmp = stack
    result = _schemathesis(st.url, tmp / "report.json",
                           "--header", f"Authorization: Bearer {TOKEN}")
    assert result["operations"]["tested"] == result["operations"]["selected"] >= 28
    assert all(p["status"] == "success" for p in result["phases"].values()), result["phases"]
    # it reached the real robot with the token: a recording of arm0 was started (and stopped;
    # maybe deleted since, by DELETE /api/recordings/{name})
    assert "robot arm0: recording to" in st.log("serve"), "no recording was made"


def test_document_states_auth_only_with_a_token():
    """Without a token no endpoint needs one: the document then has no security scheme and
    no 401 (the contract run above is the token's case)."""
    def document(token: str | None) -> dict:
        app = create_app(DashboardOptions(open_session=lambda: None, token=token,
                                          viser_port=None))
        return app.openapi()  # the document only: no lifespan, no Zenoh session

    def auth_parts(doc: dict) -> tuple[set, set]:
        ops = [(f"{m.upper()} {p}", op) for p, item in doc["paths"].items()
               for m, op in item.items()]
        return ({label for label, op in ops if op.get("security")},
                {label for label, op in ops if "401" in op["responses"]})

    secured, unauthorized = auth_parts(document(TOKEN))
    assert secured == unauthorized and "POST /api/robots/{robot_id}/cmd/inject" in secured
    assert {"POST /api/robots/{robot_id}/recording", "PUT /api/scene"} & secured == {
        "POST /api/robots/{robot_id}/recording"}
    plain = document(None)
    assert auth_parts(plain) == (set(), set()) and "securitySchemes" not in plain["components"]
