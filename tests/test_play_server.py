"""`dreamer4 play` without a browser: protocol validation, key coalescing, the deterministic session,
recording + replay, and the server over real sockets (origin/Host guards, bad messages, floods,
two tabs, a disconnect mid-frame). A tiny random model; no data/ or runs/ needed."""

import asyncio
import base64
import http.client
import json
import os
import socket
import struct
import time

import numpy as np
import pytest
from tornado.httpclient import HTTPClientError, HTTPRequest
from tornado.websocket import websocket_connect

from dreamer4.envs.crafter import ACTION_NAMES
from dreamer4.play.keymap import KEYMAP, NOOP, KeyState
from dreamer4.play.protocol import MAX_MESSAGE_BYTES, ProtocolError, pack_frame, parse_message, unpack_frame
from dreamer4.play.record import Recorder, log_header, read_log
from dreamer4.play.server import BUSY_CODE, PlayServer, allowed_hosts
from dreamer4.play.session import PlayError, PlaySession, replay
from dreamer4.play.testing import tiny_starts, tiny_world_model

LEFT, RIGHT, DO = (ACTION_NAMES.index(a) for a in ("move_left", "move_right", "do"))


# --------------------------------------------------------------------------- protocol


def test_parse_message_accepts_the_protocol():
    assert parse_message('{"type": "key", "key": "a", "down": true}').fields == {"key": "a", "down": True}
    assert parse_message('{"type": "reset"}').fields == {}
    assert parse_message('{"type": "reset", "seed": 7}').fields == {"seed": 7}
    assert parse_message('{"type": "set", "k": 8, "domain": "nether"}').fields == {"k": 8, "domain": "nether"}
    assert parse_message('{"type": "pause", "on": false}').type == "pause"


@pytest.mark.parametrize("data, says", [
    ('{"type": "key", "key": "a"', "malformed JSON"),
    ("[1, 2]", "must be a JSON object"),
    ('{"key": "a"}', "unknown message type None"),
    ('{"type": "teleport"}', "unknown message type 'teleport'; valid types: key, release"),
    ('{"type": "record", "on": true, "path": "/etc/passwd"}', "unknown key(s) 'path'; valid keys: on"),
    ('{"type": "key", "key": "q", "down": true}', "not a game key"),
    ('{"type": "key", "key": "a"}', "missing 'down'"),
    ('{"type": "pause", "on": 1}', "pause.on must be true or false"),
    ('{"type": "set", "k": true}', "set.k must be an integer"),
    ('{"type": "set", "k": 3}', "set.k=3 is not offered; valid: 1, 2, 4, 8"),
    ('{"type": "set", "fps": 100000}', "set.fps=100000 must lie in [1, 120]"),
    ('{"type": "set", "domain": "end"}', "not a domain; valid: overworld, nether"),
    ('{"type": "set"}', "give at least one of"),
    ('{"type": "reset", "seed": -1}', "reset.seed must lie in"),
    ('{"type": "reset", "seed": NaN}', "malformed JSON"),
    (b"\x00\x01", "binary messages are not accepted"),
    (json.dumps({"type": "reset", "pad": "x" * MAX_MESSAGE_BYTES}), f"exceeds the {MAX_MESSAGE_BYTES}-byte limit"),
])
def test_parse_message_rejects_with_one_line(data, says):
    with pytest.raises(ProtocolError) as e:
        parse_message(data)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_frame_messages_round_trip():
    model, real = (np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(2))
    header, m, r = unpack_frame(pack_frame({"t": 3}, model, real))
    assert header["t"] == 3 and header["real"] and (m == model).all() and (r == real).all()
    assert unpack_frame(pack_frame({"t": 1}, model))[2] is None


# --------------------------------------------------------------------------- keys


def test_keys_follow_crafter_gui_and_coalesce():
    keys = KeyState()
    assert keys.take_action() == NOOP
    keys.press("a")
    keys.release("a")  # a tap between two steps is not lost ...
    assert keys.take_action() == LEFT
    assert keys.take_action() == NOOP  # ... and taken once
    keys.press("d")
    keys.press("space")
    assert keys.take_action() == DO  # the latest press wins
    assert keys.take_action() == RIGHT  # then the first held key in keymap order (d before space)
    for _ in range(10000):  # a flood is one decision per step
        keys.press("a")
        keys.release("a")
    keys.release(None)
    assert keys.take_action() == LEFT and keys.take_action() == NOOP
    assert set(KEYMAP) == {"a", "d", "w", "s", "space", "tab", "r", "t", "f", "p", "1", "2", "3", "4", "5", "6"}


# --------------------------------------------------------------------------- session, record, replay


@pytest.fixture(scope="module")
def model():
    return tiny_world_model()


@pytest.fixture(scope="module")
def starts(model):
    return tiny_starts()


def session(model, starts, **kw):
    return PlaySession(model, k=2, prefix=starts.prefix, starts=starts, compile=False, **kw)


def test_session_restart_replays_noise_and_actions_change_frames(model, starts):
    s = session(model, starts)
    first = s.reset()
    assert (first.t, first.seed, first.context) == (0, 0, starts.frames)
    assert (first.model == starts.get(0, "overworld").frames[-1]).all()  # step 0 shows the last real frame
    noop = [s.step(NOOP).hash for _ in range(3)]
    s.restart()
    assert [s.step(NOOP).hash for _ in range(3)] == noop  # same start, same noise, same actions
    s.restart()
    moved = s.step(LEFT)
    assert moved.hash != noop[0] and moved.action == LEFT and moved.real is not None
    assert s.events[0] == {"event": "reset", "seed": 0, "domain": "overworld", "k": 2}
    with pytest.raises(PlayError, match="not a Crafter action id"):
        s.step(17)
    with pytest.raises(PlayError, match="must divide K_max"):
        s.set_k(3)


def test_recording_replays_bit_for_bit(model, starts, tmp_path):
    s = session(model, starts)
    s.reset()
    s.step(LEFT)
    rec = Recorder(tmp_path, log_header(s), s.events, fps=10, seed=s.seed)  # begins mid-stream
    s.listeners.append(rec.event)
    shown = []
    for action in (RIGHT, DO, NOOP):
        shown.append(s.step(action))
        rec.frame(shown[-1])
    s.set_k(4)  # K changes and a domain switch are part of the log
    for action in (LEFT, LEFT):
        shown.append(s.step(action))
        rec.frame(shown[-1])
    shown.append(s.reset(0, "nether"))
    rec.frame(shown[-1])
    shown.append(s.step(DO))
    rec.frame(shown[-1])
    info = rec.close()
    assert info["frames"] == 7 and (tmp_path / info["log"]).is_file() and (tmp_path / info["video"]).stat().st_size > 0
    import cv2

    video = cv2.VideoCapture(str(tmp_path / info["video"]))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 7 and int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 2 * 64 * 4

    header, events = read_log(tmp_path / info["log"])
    assert header["video_from"] == {"start": 1, "t": 2} and header["compile"] is False
    assert [e["event"] for e in events] == ["reset"] + ["step"] * 4 + ["k", "step", "step", "reset", "step"]
    fresh = session(model, starts, noise_seed=header["noise_seed"])
    replayed = [(ev, f) for ev, f in replay(fresh, events) if ev["event"] == "step"]
    assert [f.hash for _, f in replayed] == [ev["hash"] for ev, _ in replayed]
    assert [f.hash for _, f in replayed][1:] == [f.hash for f in shown if f.t > 0]


def test_read_log_names_the_problem(tmp_path):
    bad = tmp_path / "x.jsonl"
    bad.write_text('{"kind": "something else"}\n')
    with pytest.raises(PlayError, match="is not a play log"):
        read_log(bad)
    bad.write_text("{oops\n")
    with pytest.raises(PlayError, match="line 1: not JSON"):
        read_log(bad)
    with pytest.raises(PlayError, match="cannot read play log"):
        read_log(tmp_path / "missing.jsonl")


# --------------------------------------------------------------------------- server over sockets


@pytest.fixture
def server(model, starts, tmp_path):
    srv = PlayServer(model, port=0, record_dir=tmp_path / "rec", k=2, fps=30, prefix=starts.prefix, starts=starts,
                     compile=False, log=lambda text: None)
    srv.start_background()
    yield srv
    srv.stop()
    assert srv.stats["errors"] == 0, "a step raised inside the generator thread"


class Client:
    """A blocking WebSocket client on its own event loop (the server runs on another thread)."""

    def __init__(self, srv, origin: str | None = "own", path="/ws"):
        self.loop = asyncio.new_event_loop()
        headers = {} if origin is None else {"Origin": srv.url.rstrip("/") if origin == "own" else origin}
        req = HTTPRequest(f"ws://127.0.0.1:{srv.port}{path}", headers=headers, connect_timeout=10)
        self.conn = self.run(lambda: websocket_connect(req, max_message_size=1 << 26))

    def run(self, make, timeout: float | None = None):
        """Run the awaitable `make()` creates on this client's loop (tornado binds futures to the
        loop that is running when they are made)."""
        async def main():
            return await asyncio.wait_for(make(), timeout)

        return self.loop.run_until_complete(main())

    def send(self, message) -> None:
        data = message if isinstance(message, (str, bytes)) else json.dumps(message)
        self.run(lambda: self.conn.write_message(data, binary=isinstance(data, bytes)))

    def recv(self, timeout: float = 20.0):
        return self.run(self.conn.read_message, timeout)

    def until(self, pred, timeout: float = 30.0, what: str = "message"):
        """Read until `pred(kind, value)` holds; returns the value. Frames come as ("frame", header)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.recv(max(0.1, deadline - time.monotonic()))
            if m is None:
                raise AssertionError(f"socket closed ({self.conn.close_code}) while waiting for {what}")
            item = ("frame", unpack_frame(m)[0]) if isinstance(m, bytes) else ("text", json.loads(m))
            if pred(*item):
                return item[1]
        raise AssertionError(f"no {what} within {timeout} s")

    def frame(self, pred=lambda h: True, **kw):
        return self.until(lambda kind, v: kind == "frame" and pred(v), what="frame", **kw)

    def error(self, **kw) -> str:
        return self.until(lambda kind, v: kind == "text" and v["type"] == "error", what="error reply", **kw)["error"]

    def close(self) -> None:
        self.conn.close()
        self.run(lambda: asyncio.sleep(0.05))
        self.loop.close()


def wait_released(srv, timeout=10.0):
    deadline = time.monotonic() + timeout
    while srv.active is not None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert srv.active is None, "the server still holds the departed tab's slot"


def http_get(srv, path="/", host=None):
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
    conn.request("GET", path, headers={"Host": host or f"127.0.0.1:{srv.port}"})
    r = conn.getresponse()
    return r.status, r.read().decode()


def test_page_is_served_to_its_own_host_only(server):
    status, body = http_get(server)
    assert status == 200 and "window.playState" in body
    assert http_get(server, host=f"localhost:{server.port}")[0] == 200
    status, body = http_get(server, host=f"evil.example:{server.port}")  # DNS rebinding
    assert status == 403 and "unexpected Host header" in body
    for path in ("/page.html", "/../../etc/passwd", "/static/session.py", "/ws/../"):
        assert http_get(server, path)[0] in (400, 404)  # no route serves files
    assert f"127.0.0.1:{server.port}" in allowed_hosts("127.0.0.1", server.port)
    assert not any("evil" in h for h in allowed_hosts("0.0.0.0", 80))


@pytest.mark.parametrize("origin", ["http://evil.example", "null", None, "http://127.0.0.1:1"])
def test_socket_accepts_only_the_pages_origin(server, origin):
    with pytest.raises(HTTPClientError) as e:
        Client(server, origin=origin)
    assert e.value.code == 403
    c = Client(server)
    assert c.until(lambda k, v: k == "text" and v["type"] == "hello")["ks"] == [1, 2, 4, 8]
    c.close()


def test_bad_messages_get_one_line_errors_and_play_goes_on(server):
    c = Client(server)
    c.frame(lambda h: h["t"] >= 2)
    for bad, says in (("{nope", "malformed JSON"), ('{"type": "fly"}', "unknown message type"),
                      ('{"type": "record", "on": true, "file": "/etc/passwd"}', "unknown key(s) 'file'"),
                      ("x" * 4000, "exceeds the 1024-byte limit"), (b"\x89PNG", "binary messages"),
                      ('{"type": "step"}', "the game is running")):
        c.send(bad)
        assert says in c.error()
    t = c.frame()["t"]
    assert c.frame(lambda h: h["t"] >= t + 3)  # still streaming
    c.send("x" * (100 * 1024))  # past the hard limit: tornado closes with 1009 (message too big)
    with pytest.raises(AssertionError, match=r"socket closed \(1009\)"):
        c.frame(timeout=10)
    wait_released(server)
    again = Client(server)  # the server keeps serving
    assert again.frame(lambda h: h["t"] >= 1)
    again.close()


def test_a_key_flood_is_coalesced_and_the_rate_stays(server):
    c = Client(server)
    c.frame(lambda h: h["t"] >= 1)
    t0, start = time.monotonic(), server.stats["steps"]
    for i in range(1500):  # as fast as the socket takes them
        c.send({"type": "key", "key": "d" if i % 2 else "a", "down": bool(i % 3)})
    c.send({"type": "release"})
    c.send({"type": "key", "key": "space", "down": True})
    h = c.frame(lambda h: h["action"] == "do", timeout=30)
    steps, seconds = server.stats["steps"] - start, time.monotonic() - t0
    assert steps <= 30 * seconds + 3, f"{steps} steps in {seconds:.2f} s: key events sped up generation"
    assert h["t"] > 1
    c.close()


def test_second_tab_is_refused_and_the_first_plays_on(server):
    first = Client(server)
    first.frame(lambda h: h["t"] >= 1)
    second = Client(server)
    busy = second.until(lambda k, v: k == "text", what="busy reply")
    assert busy["type"] == "busy" and "another tab" in busy["error"]
    assert second.recv() is None and second.conn.close_code == BUSY_CODE
    t = first.frame()["t"]
    assert first.frame(lambda h: h["t"] >= t + 2)
    first.close()
    wait_released(server)
    third = Client(server)  # the slot is free once the first tab left
    assert third.frame(lambda h: h["t"] >= 1)
    third.close()


def test_disconnect_mid_frame_frees_the_slot(server):
    """A raw client that vanishes (TCP reset) halfway through reading a frame."""
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nUpgrade: websocket\r\n"
               f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Origin: http://127.0.0.1:{server.port}\r\n\r\n").encode())
    data = b""
    while b"\r\n\r\n" not in data:
        data += s.recv(4096)
    assert data.startswith(b"HTTP/1.1 101")
    while True:  # read until we are inside a binary frame (opcode 2), then reset the connection
        data += s.recv(4096)
        if b"\x82" in data.split(b"\r\n\r\n", 1)[1]:
            break
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()
    wait_released(server)
    c = Client(server)
    assert c.frame(lambda h: h["t"] >= 2)
    c.close()


def test_pause_step_restart_and_record_over_the_socket(server, tmp_path):
    c = Client(server)
    c.frame(lambda h: h["t"] >= 1)
    c.send({"type": "pause", "on": True})
    c.until(lambda k, v: k == "text" and v.get("type") == "state" and v["paused"])
    c.send({"type": "restart"})
    assert c.frame(lambda h: h["t"] == 0)["seed"] == 0
    c.send({"type": "record", "on": True})
    c.until(lambda k, v: k == "text" and v.get("type") == "state" and v["recording"])
    hashes = []
    for key in (None, "a", None):
        if key:
            c.send({"type": "key", "key": key, "down": True})
            c.send({"type": "key", "key": key, "down": False})
        c.send({"type": "step"})
        hashes.append(c.frame(lambda h: h["t"] == len(hashes) + 1))
    assert [h["action"] for h in hashes] == ["noop", "move_left", "noop"]
    c.send({"type": "record", "on": False})
    done = c.until(lambda k, v: k == "text" and v.get("type") == "recorded", what="recorded")
    assert done["frames"] == 3 and "/" not in done["log"]  # server-made names, no paths
    header, events = read_log(server.record_dir / done["log"])
    assert [e["hash"] for e in events if e["event"] == "step"] == [h["hash"] for h in hashes]
    c.send({"type": "restart"})  # same start and noise: the noop step repeats exactly
    c.frame(lambda h: h["t"] == 0)
    c.send({"type": "step"})
    assert c.frame(lambda h: h["t"] == 1)["hash"] == hashes[0]["hash"] != hashes[1]["hash"]
    c.send({"type": "set", "k": 4})
    c.until(lambda k, v: k == "text" and v.get("type") == "state" and v["k"] == 4)
    c.send({"type": "step"})
    assert c.frame(lambda h: h["t"] == 2)["k"] == 4
    c.close()


def test_a_step_flood_while_paused_is_bounded(server):
    c = Client(server)
    c.frame(lambda h: h["t"] >= 1)
    c.send({"type": "pause", "on": True})
    c.until(lambda k, v: k == "text" and v.get("type") == "state" and v["paused"])
    time.sleep(0.2)
    t0 = server.session.t
    for _ in range(40):
        c.send({"type": "step"})
    refused = 0
    while True:  # each step is taken (a frame) or refused (a one-line error; at most 10 a second are sent)
        try:
            m = c.recv(timeout=2.0)
        except asyncio.TimeoutError:
            break
        if isinstance(m, str):
            refused += "already pending" in json.loads(m).get("error", "")
    taken = server.session.t - t0
    assert refused > 0 and 1 <= taken <= 40 - refused
    c.send({"type": "pause", "on": False})  # resuming drops pending steps: the target rate holds
    time.sleep(0.3)
    s0, t1 = server.stats["steps"], time.monotonic()
    time.sleep(1.0)
    assert server.stats["steps"] - s0 <= 30 * (time.monotonic() - t1) + 3
    c.close()
