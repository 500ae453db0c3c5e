"""The play server: one page, one WebSocket, one generator thread (docs/play.md).

Threads. Tornado's event loop owns the sockets: it parses every client message (`protocol`), updates
the key state and the pause/step/fps flags at once, and queues the controls that touch the model
(reset, restart, K, domain, record). One generator thread owns the `PlaySession`: it applies queued
controls between steps and steps at the target rate (a steady schedule; after a stall it restarts
from now instead of bursting to catch up). Key events never wake it, so a flood of them changes
which action the next step takes, never how fast steps come.

Policies
- Sessions: one player at a time. A second tab gets `{"type": "busy"}` and close code 4409, and the
  first plays on. A new connection restarts the current start context (a reload starts clean).
- Backpressure: at most one frame is in flight per socket; a newer frame replaces one waiting behind
  it (counted as dropped), so a slow page sees fresh frames, and memory stays flat.
- Trust nothing: the page and the socket answer only requests whose Host header names this server
  (a DNS-rebinding guard), the socket only the page's own origin (`Origin` must be present and equal
  to `http://<allowed host>`); bad messages get a one-line error (at most 10 a second, the rest are
  dropped) and are otherwise ignored; messages over 64 KiB close the socket (1009); no route serves
  files, and no client value is ever used as a path.
- Failures inside a step (a bug) are printed with their traceback on the server's stderr, reported to
  the page in one line, and pause the game; the server keeps serving.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import socket
import sys
import threading
import time
import traceback
from collections import deque
from importlib import resources
from pathlib import Path

import tornado.httpserver
import tornado.netutil
import tornado.web
import tornado.websocket
from tornado.ioloop import IOLoop

from dreamer4.envs.crafter import ACTION_NAMES, DOMAINS
from dreamer4.play.keymap import CONTROL_KEYS, KEYMAP, KeyState
from dreamer4.play.protocol import (HARD_MAX_MESSAGE_BYTES, MAX_FPS, MAX_MESSAGE_BYTES, MAX_SEED, Message,
                                    ProtocolError, pack_frame, parse_message)
from dreamer4.play.record import Recorder, log_header
from dreamer4.play.session import Frame, PlayError, PlaySession, StartContexts

BUSY_CODE = 4409  # WebSocket close code (4000–4999: application-defined): another tab is playing
MAX_COMMANDS = 16  # queued model controls; more are refused (resets coalesce before that)
MAX_PENDING_STEPS = 8  # single steps queued while paused
ERRORS_PER_SECOND = 10


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def allowed_hosts(host: str, port: int) -> set[str]:
    """Host header values (lowercase) that name this server: its loopback names, the bound address,
    and for a wildcard bind the machine's names and addresses."""
    names = {"127.0.0.1", "localhost", "[::1]"}
    bare = host.strip("[]")
    if not is_loopback(host):
        names.add(f"[{bare}]" if ":" in bare else bare)
        if bare in ("0.0.0.0", "::", ""):
            for name in {socket.gethostname(), socket.getfqdn()}:
                names.add(name)
                try:
                    for info in socket.getaddrinfo(name, None):
                        addr = info[4][0]
                        names.add(f"[{addr}]" if ":" in addr else addr)
                except OSError:
                    pass
    hosts = {f"{n.lower()}:{port}" for n in names}
    if port == 80:
        hosts |= {n.lower() for n in names}
    return hosts


class _ErrorBudget:
    """Token bucket for error replies, so a flood of bad messages cannot make the server flood back."""

    def __init__(self, rate: float = ERRORS_PER_SECOND):
        self.rate, self.tokens, self.last, self.dropped = rate, rate, time.monotonic(), 0

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.rate, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens >= 1:
            self.tokens -= 1
            return True
        self.dropped += 1
        return False


class _Guarded(tornado.web.RequestHandler):
    def initialize(self, server: "PlayServer"):
        self.server = server

    def prepare(self):
        host = (self.request.headers.get("Host") or "").lower()
        if host not in self.server.hosts:
            self.send_error(403, reason=f"unexpected Host header; open {self.server.url}")

    def write_error(self, status_code: int, **kwargs):
        self.set_header("Content-Type", "text/plain; charset=utf-8")
        self.finish(f"{status_code} {self._reason}\n")


class PageHandler(_Guarded):
    def get(self):
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.set_header("Cache-Control", "no-store")
        self.set_header("X-Content-Type-Options", "nosniff")
        self.set_header("Content-Security-Policy", "default-src 'none'; script-src 'unsafe-inline'; "
                        "style-src 'unsafe-inline'; img-src data:; connect-src 'self'; frame-ancestors 'none'")
        self.finish(self.server.page)


class PlaySocket(tornado.websocket.WebSocketHandler):
    """One browser tab. All methods run on the event loop."""

    def initialize(self, server: "PlayServer"):
        self.server = server
        self.sending, self.pending, self.dropped, self.lost = False, None, 0, False
        self.budget = _ErrorBudget()

    def prepare(self):
        headers = self.request.headers
        if (headers.get("Host") or "").lower() not in self.server.hosts:
            raise tornado.web.HTTPError(403, reason=f"unexpected Host header; open {self.server.url}")
        origin = headers.get("Origin")
        if origin is None or origin.lower() not in self.server.origins:
            raise tornado.web.HTTPError(403, reason="only this server's own page may open the socket")

    def check_origin(self, origin: str) -> bool:
        return origin.lower() in self.server.origins  # prepare() already required it; kept as a second lock

    def open(self):
        if not self.server.claim(self):
            self.write_message(json.dumps({"type": "busy", "error": "another tab is playing on this server; "
                                           "close it (or its connection) and retry"}))
            self.close(BUSY_CODE, "another tab is playing")
            return
        self.write_message(json.dumps(self.server.hello()))

    def on_message(self, data):
        if self.server.active is not self:
            return  # a refused tab's last words
        try:
            self.server.handle(self, parse_message(data, self.server.session.ks))
        except ProtocolError as e:
            self.error(str(e))

    def on_close(self):
        self.lost = True
        self.server.release(self)

    # ----------------------------------------------------------------- sending (event loop only)

    def error(self, text: str) -> None:
        if self.budget.take():
            dropped, self.budget.dropped = self.budget.dropped, 0
            self.send_json({"type": "error", "error": text + (f" ({dropped} more errors dropped)" if dropped else "")})

    def send_json(self, obj: dict) -> None:
        if self.lost:
            return
        try:
            self.write_message(json.dumps(obj))
        except tornado.websocket.WebSocketClosedError:
            self.lost = True

    def offer(self, data: bytes) -> None:
        """A new frame: send it now, or keep it as the one waiting behind the frame in flight."""
        if self.lost:
            return
        if self.sending:
            if self.pending is not None:
                self.dropped += 1
            self.pending = data
            return
        self._send(data)

    def _send(self, data: bytes) -> None:
        self.sending = True
        try:
            future = self.write_message(data, binary=True)
        except tornado.websocket.WebSocketClosedError:
            self.lost, self.sending = True, False
            return
        future.add_done_callback(self._sent)

    def _sent(self, future) -> None:
        self.sending = False
        if future.cancelled() or future.exception() is not None:
            self.lost = True  # the peer went away mid-frame; on_close releases the slot
            return
        if self.pending is not None:
            data, self.pending = self.pending, None
            self._send(data)


class PlayServer:
    """Serve `model` (module docstring). `listen` + `serve_forever` for the command line;
    `start_background` runs it on its own thread (tests, `dreamer4 play --measure`)."""

    def __init__(self, model, *, host: str = "127.0.0.1", port: int = 8765, record_dir: str | Path = "runs/play",
                 k: int = 4, fps: int = 20, seed: int = 0, domain: str = "overworld", prefix: int = 32,
                 noise_seed: int = 0, real: bool = True, starts: StartContexts | None = None,
                 video: str = "mp4", compile: bool | None = None, log=None):
        if not 1 <= fps <= MAX_FPS:
            raise PlayError(f"--fps={fps} must lie in [1, {MAX_FPS}]")
        self.session = PlaySession(model, k=k, seed=seed, domain=domain, prefix=prefix, noise_seed=noise_seed,
                                   starts=starts, compile=compile)
        self.host, self.port, self.record_dir, self.video = host, port, Path(record_dir), video
        self.fps, self.show_real, self.paused = fps, real, False
        self.log = log or (lambda text: print(f"dreamer4 play: {text}", file=sys.stderr, flush=True))
        self.page = resources.files("dreamer4.play").joinpath("page.html").read_text()
        self.keys = KeyState()
        self.cond = threading.Condition()
        self.commands: deque = deque()
        self.step_pending = 0
        self.active: PlaySocket | None = None
        self.recorder: Recorder | None = None
        self.loop: IOLoop | None = None
        self.http = None
        self.hosts: set[str] = set()
        self.origins: set[str] = set()
        self._stopping = False
        self._worker: threading.Thread | None = None
        self._thread: threading.Thread | None = None
        self._step_times: deque = deque(maxlen=256)
        self.stats = {"steps": 0, "errors": 0}

    @property
    def url(self) -> str:
        """The page's address (a wildcard bind is shown as its loopback address)."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else "[::1]" if self.host == "::" else self.host
        host = f"[{host}]" if ":" in host and not host.startswith("[") else host
        return f"http://{host}:{self.port}/"

    # ----------------------------------------------------------------- lifecycle

    def listen(self) -> str:
        """Bind and attach to the current event loop; returns the page's URL."""
        app = tornado.web.Application(
            [(r"/", PageHandler, {"server": self}), (r"/ws", PlaySocket, {"server": self})],
            websocket_max_message_size=HARD_MAX_MESSAGE_BYTES,
            # Pings find peers that vanished without closing (a killed tab, a pulled cable).
            websocket_ping_interval=10, websocket_ping_timeout=10)
        self.http = tornado.httpserver.HTTPServer(app, max_body_size=4096, max_header_size=16384)
        try:
            sockets = tornado.netutil.bind_sockets(self.port, address=self.host)
        except OSError as e:
            raise PlayError(f"cannot listen on {self.host}:{self.port} ({e.strerror}); "
                            f"pick another --port (0: any free one)") from None
        self.http.add_sockets(sockets)
        self.port = sockets[0].getsockname()[1]
        self.loop = IOLoop.current()
        self.hosts = allowed_hosts(self.host, self.port)
        self.origins = {f"http://{h}" for h in self.hosts}
        return self.url

    def start_worker(self) -> None:
        self._worker = threading.Thread(target=self._run, name="play-generator", daemon=True)
        self._worker.start()

    def serve_forever(self) -> None:
        """Listen (if not yet), run the generator, block on the event loop until `stop`/Ctrl-C."""
        if self.loop is None:
            self.listen()
        self.start_worker()
        try:
            self.loop.start()
        except KeyboardInterrupt:
            pass
        finally:
            self._shutdown()

    def start_background(self, timeout: float = 30.0) -> str:
        """Run the event loop on a thread of its own; returns the URL once listening."""
        ready, failure = threading.Event(), []

        def main():
            asyncio.set_event_loop(asyncio.new_event_loop())
            try:
                self.listen()
            except BaseException as e:  # handed to the caller below
                failure.append(e)
                ready.set()
                return
            ready.set()
            self.loop.start()
            self.loop.close(all_fds=True)

        self._thread = threading.Thread(target=main, name="play-server", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise PlayError(f"play server did not start listening within {timeout:.0f} s")
        if failure:
            raise failure[0]
        self.start_worker()
        return self.url

    def stop(self) -> None:
        """Stop the generator and the event loop (any thread)."""
        with self.cond:
            self._stopping = True
            self.cond.notify_all()
        if self.loop is not None:
            self.loop.add_callback(self._close_loop)
        for t in (self._worker, self._thread):
            if t is not None and t is not threading.current_thread():
                t.join(timeout=30)

    def _close_loop(self) -> None:
        if self.active is not None:
            self.active.close(1001, "server stopping")
        if self.http is not None:
            self.http.stop()
        self.loop.stop()

    def _shutdown(self) -> None:
        with self.cond:
            self._stopping = True
            self.cond.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=30)
        self._finish_recording(None)

    # ----------------------------------------------------------------- event loop side

    def hello(self) -> dict:
        model = self.session.model
        cards = {part: {"config_hash": c.get("config_hash"), "steps": c.get("steps"),
                        "sha256": (c.get("sha256") or "")[:12] or None} for part, c in model.cards.items()}
        return {"type": "hello", "model": model.name, "cards": cards, "keymap": KEYMAP, "controls": CONTROL_KEYS,
                "actions": list(ACTION_NAMES), "ks": list(self.session.ks), "domains": list(DOMAINS),
                "max_fps": MAX_FPS, "max_message_bytes": MAX_MESSAGE_BYTES, "context_max": self.session.starts.frames,
                **self.state()}

    def state(self) -> dict:
        s = self.session
        return {"paused": self.paused, "k": s.k, "fps": self.fps, "domain": s.domain, "seed": s.seed,
                "real": self.show_real, "recording": self.recorder is not None}

    def claim(self, conn: PlaySocket) -> bool:
        with self.cond:
            if self.active is not None and not self.active.lost:
                return False
            if self.active is not None:  # a lost tab whose close is still on its way: its recording ends
                self.commands.append(("record", False))
            self.active = conn
            self.keys.clear()
            self.paused, self.step_pending = False, 0
            # Not cleared: a departed tab's ("record", False) must still run before this one begins.
            self.commands.append(("begin",))
            self.cond.notify_all()
        return True

    def release(self, conn: PlaySocket) -> None:
        with self.cond:
            if self.active is not conn:
                return
            self.active = None
            self.keys.clear()
            self.step_pending = 0
            self.commands.clear()
            self.commands.append(("record", False))  # a recording ends with its tab
            self.cond.notify_all()

    def handle(self, conn: PlaySocket, msg: Message) -> None:
        """Act on a valid message (event loop); `ProtocolError` for one refused in this state."""
        f = msg.fields
        if msg.type == "key":
            (self.keys.press if f["down"] else self.keys.release)(f["key"])
        elif msg.type == "release":
            self.keys.release(None)
        elif msg.type == "pause":
            with self.cond:
                self.paused = f["on"]
                if not self.paused:
                    self.step_pending = 0  # single steps are for a paused game; resuming drops them
                self.cond.notify_all()
            conn.send_json({"type": "state", **self.state()})
        elif msg.type == "step":
            with self.cond:
                if not self.paused:
                    raise ProtocolError("step: the game is running; pause first ('.')")
                if self.step_pending >= MAX_PENDING_STEPS:
                    raise ProtocolError(f"step: {MAX_PENDING_STEPS} steps already pending; ignored")
                self.step_pending += 1
                self.cond.notify_all()
        elif msg.type == "set":
            if "fps" in f:
                self.fps = f["fps"]
            if "real" in f:
                self.show_real = f["real"]
            queued = [(name, f[name]) for name in ("k", "domain") if name in f]
            for cmd in queued:
                self._queue(cmd)
            if not queued:
                conn.send_json({"type": "state", **self.state()})
        elif msg.type == "reset":
            self._queue(("reset", f.get("seed")))
        elif msg.type == "restart":
            self._queue(("restart",))
        elif msg.type == "record":
            self._queue(("record", f["on"]))

    def _queue(self, cmd: tuple) -> None:
        with self.cond:
            starts = ("reset", "restart")
            if cmd[0] in starts and self.commands and self.commands[-1][0] in starts:
                self.commands[-1] = cmd  # a burst of resets: only the last start is ever seen
            elif len(self.commands) >= MAX_COMMANDS:
                raise ProtocolError(f"busy: {MAX_COMMANDS} controls pending; '{cmd[0]}' ignored")
            else:
                self.commands.append(cmd)
            self.cond.notify_all()

    def _post(self, conn: PlaySocket | None, method: str, *args) -> None:
        """Call `conn.method(*args)` on the event loop (from the generator thread)."""
        if conn is not None and self.loop is not None:
            self.loop.add_callback(getattr(conn, method), *args)

    # ----------------------------------------------------------------- generator thread

    def _run(self) -> None:
        due = 0.0
        while True:
            with self.cond:
                while True:
                    if self._stopping:
                        return
                    if self.commands:
                        break
                    ready = self.active is not None and self.session.start is not None
                    now = time.perf_counter()
                    if ready and (self.step_pending or (not self.paused and now >= due)):
                        break
                    self.cond.wait(None if not ready or self.paused else due - now)
                conn = self.active
                cmds = list(self.commands)
                self.commands.clear()
                if not cmds and self.step_pending:
                    self.step_pending -= 1
            try:
                if cmds:
                    for cmd in cmds:
                        self._apply(conn, cmd)
                    due = 0.0
                    continue
                cold = not self.session.warm
                if cold:
                    self._post(conn, "send_json", {"type": "status", "text": f"first step at K={self.session.k}: "
                                                   f"compiling the streaming pass where enabled (one-off)…"})
                self._publish(conn, self.session.step(self.keys.take_action()))
                if cold:
                    self._post(conn, "send_json", {"type": "status", "text": ""})
                now, period = time.perf_counter(), 1.0 / self.fps
                due = due + period if now - due < period else now + period
            except Exception as e:  # a bug: keep serving, but say so and stop stepping
                self.stats["errors"] += 1
                traceback.print_exc()
                with self.cond:
                    self.paused = True
                self._post(conn, "send_json", {"type": "error", "error": f"server error, game paused: "
                                               f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"})
                self._post(conn, "send_json", {"type": "state", **self.state()})

    def _apply(self, conn: PlaySocket | None, cmd: tuple) -> None:
        s, kind = self.session, cmd[0]
        if kind == "record":
            self._record(conn, cmd[1])
            return
        if conn is None:
            return  # the tab left while its controls were queued
        if kind == "k":
            s.set_k(cmd[1])
        else:
            seed, domain = s.seed, s.domain  # begin (a new tab), restart
            if kind == "reset":
                seed = cmd[1]
            elif kind == "domain":
                domain = cmd[1]
            if seed is None:  # Enter: the next world seed
                seed = (s.seed + 1) % (MAX_SEED + 1) if s.start is not None else s.seed
            cold = not s.starts.cached(seed, domain)
            if cold:
                self._post(conn, "send_json", {"type": "status", "text": f"generating world {seed} ({domain}) "
                                               f"and its contractor prefix…"})
            self._publish(conn, s.reset(seed, domain))
            if cold:
                self._post(conn, "send_json", {"type": "status", "text": ""})
        self._post(conn, "send_json", {"type": "state", **self.state()})

    def _record(self, conn: PlaySocket | None, on: bool) -> None:
        if on and self.recorder is None and self.session.start is not None and conn is not None:
            rec = Recorder(self.record_dir, log_header(self.session), self.session.events, self.fps,
                           self.session.seed, video=self.video)
            self.session.listeners.append(rec.event)
            self.recorder = rec
            self.log(f"recording to {rec.log_path}")
        elif not on and self.recorder is not None:
            self._finish_recording(conn)
        self._post(conn, "send_json", {"type": "state", **self.state()})

    def _finish_recording(self, conn: PlaySocket | None) -> None:
        rec, self.recorder = self.recorder, None
        if rec is None:
            return
        self.session.listeners.remove(rec.event)
        info = rec.close()
        self.log(f"recorded {info['frames']} frames: {self.record_dir / (info['video'] or '-')} + "
                 f"{self.record_dir / info['log']}")
        self._post(conn, "send_json", {"type": "recorded", **info})

    def _publish(self, conn: PlaySocket | None, frame: Frame) -> None:
        now = time.perf_counter()
        if frame.t > 0:
            self.stats["steps"] += 1
            self._step_times.append(now)
        recent = [t for t in self._step_times if now - t <= 1.0]
        header = {"start": frame.start, "t": frame.t, "seed": frame.seed, "domain": frame.domain, "k": frame.k,
                  "action": None if frame.action is None else ACTION_NAMES[frame.action],
                  "context": frame.context, "hash": frame.hash, "gen_fps": len(recent),
                  "paused": self.paused, "recording": self.recorder is not None,
                  "real_done": self.session.real_done}
        if self.recorder is not None:
            self.recorder.frame(frame)
        real = frame.real if self.show_real else None
        self._post(conn, "offer", pack_frame(header, frame.model, real))
