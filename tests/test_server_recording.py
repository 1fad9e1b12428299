"""The dashboard's recording endpoints against a real uvicorn server and real Zenoh: start
needs the token and a robot the dashboard has seen, the MCAP it writes downloads (not while
it is written) and reads back with the mcap library."""

from __future__ import annotations

import io
import json
import time

import httpx
import zenoh
from mcap.reader import make_reader

from detector import wire
from detector.summary import Summarizer
from detector.transport import explicit_config
from server.testing import SyntheticRobot, fresh_dashboard, index_message, wait_until

TOKEN = "recording-token-for-tests"


def test_record_stop_download(tmp_path):
    _, dashboard, listen = fresh_dashboard(token=TOKEN, record_dir=tmp_path)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with dashboard as server:
        url = f"{server.url}/api/robots/arm0/recording"
        session = zenoh.open(explicit_config(connect=[listen]))
        robot = SyntheticRobot(session)
        try:
            assert httpx.post(url).status_code == 401
            assert httpx.post(url, headers=auth).status_code == 404  # not seen yet
            idle = httpx.get(url)  # nothing recorded: a status all the same (the page polls it)
            assert idle.status_code == 200 and idle.json()["recording"] is False, idle.text
            # a summary (not recorded below) makes the robot known: the dashboard takes no
            # robot's 1 kHz index by default
            first = Summarizer()
            first.add(wire.convert(index_message(0, time.time()), wire.Index))
            robot.pubs["summary"].put(wire.encode(first.flush()))
            wait_until(lambda: httpx.get(f"{server.url}/api/robots").json() != [], 10)
            r = httpx.post(url, headers=auth, timeout=30)  # the first start imports mcap
            assert r.status_code == 200, r.text
            name = r.json()["name"]
            assert httpx.post(url, headers=auth).status_code == 409
            t0 = time.time()
            for k in range(500):
                robot.sample(t0 + k * 1e-3)
            robot.alert("start", t0 + 0.3)
            wait_until(lambda: httpx.get(url).json().get("messages", 0) >= 1001, 15)
            assert httpx.get(url).json()["recording"] is True
            assert httpx.get(f"{server.url}/api/recordings/{name}").status_code == 409
            done = httpx.delete(url, headers=auth, timeout=30).json()
            assert done["name"] == name and done["bytes"] > 0
            assert httpx.get(url).json() == {"recording": False, "name": None,
                                             "elapsed_s": None, "messages": None,
                                             "bytes": None, "max_s": None,
                                             "max_bytes": None, "ended": None}
            assert httpx.delete(url, headers=auth).status_code == 404
            assert [f["name"] for f in httpx.get(f"{server.url}/api/recordings").json()] == [name]
            download = f"{server.url}/api/recordings/{name}"
            wait_until(lambda: httpx.get(download).status_code == 200, 15)  # 409: finishing
            data = httpx.get(download).content
            assert httpx.get(f"{server.url}/api/recordings/..%2Fx.mcap").status_code == 404
            # a finished recording is deleted with the token (there was no way to)
            assert httpx.delete(download).status_code == 401
            gone = httpx.delete(download, headers=auth)
            assert gone.status_code == 200 and gone.json() == {"name": name,
                                                               "bytes": len(data)}
            assert httpx.get(f"{server.url}/api/recordings").json() == []
            assert httpx.delete(download, headers=auth).status_code == 404
        finally:
            robot.close()
            session.close()
    reader = make_reader(io.BytesIO(data))
    topics = {}
    for _schema, channel, msg in reader.iter_messages():
        topics.setdefault(channel.topic, []).append(msg)
    states = [json.loads(m.data) for m in topics["/nullguard/robot/arm0/state"]]
    assert [s["seq"] for s in states] == list(range(1, 501))
    assert len(topics["/arm0/joint_states"]) == 500
    assert len(topics["/nullguard/robot/arm0/alert"]) == 1
    assert len(topics["/nullguard/robot/arm0/info"]) == 1


def test_a_recording_ends_by_itself_at_its_cap_and_stays_complete(tmp_path):
    """A Record button left on ends at the dashboard's cap (here 1.5 s; the default is an
    hour, 2 GiB, or a nearly full disk): the status says why, and the file is a complete MCAP
    that downloads; it cannot be deleted while it is written."""
    _, dashboard, listen = fresh_dashboard(record_dir=tmp_path, record_max_s=1.5)
    with dashboard as server:
        url = f"{server.url}/api/robots/arm0/recording"
        session = zenoh.open(explicit_config(connect=[listen]))
        robot = SyntheticRobot(session)
        try:
            first = Summarizer()
            first.add(wire.convert(index_message(0, time.time()), wire.Index))
            robot.pubs["summary"].put(wire.encode(first.flush()))
            wait_until(lambda: httpx.get(f"{server.url}/api/robots").json() != [], 10)
            r = httpx.post(url, timeout=30)
            assert r.status_code == 200, r.text
            name = r.json()["name"]
            running = httpx.get(url).json()
            assert running["recording"] is True and running["max_s"] == 1.5
            assert httpx.delete(f"{server.url}/api/recordings/{name}").status_code == 409
            t0 = time.time()
            for k in range(200):
                robot.sample(t0 + k * 1e-3)
            wait_until(lambda: httpx.get(url).json()["recording"] is False, 20)
            ended = httpx.get(url).json()["ended"]
            assert ended["name"] == name and ended["reason"] == "duration", ended
            assert ended["messages"] >= 200
            download = f"{server.url}/api/recordings/{name}"
            wait_until(lambda: httpx.get(download).status_code == 200, 15)
            data = httpx.get(download).content
        finally:
            robot.close()
            session.close()
    states = [m for _s, ch, m in make_reader(io.BytesIO(data)).iter_messages()
              if ch.topic == "/nullguard/robot/arm0/state"]
    assert len(states) == 200  # the summary at its end read back: a complete file
