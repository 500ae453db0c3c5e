"""Headless Chromium driven over the DevTools protocol on a pipe: the browser test and `--measure`.

No WebDriver and no browser download: Debian's `chromium` binary (`make chromium` installs it) is
started with `--remote-debugging-pipe`, which reads DevTools commands from fd 3 and writes replies
and events to fd 4, each a JSON message ended by a NUL byte. A few commands suffice: open a tab,
navigate, evaluate JavaScript, dispatch key events, capture a screenshot.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import queue
import shutil
import signal
import threading
import time
from pathlib import Path

# key → (DOM key, DOM code, Windows virtual key code, text) for Input.dispatchKeyEvent
_KEYS = {
    "Enter": ("Enter", "Enter", 13, "\r"), "Backspace": ("Backspace", "Backspace", 8, None),
    "Tab": ("Tab", "Tab", 9, None), " ": (" ", "Space", 32, " "), ".": (".", "Period", 190, "."),
}


class ChromiumError(RuntimeError):
    pass


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _key(key: str) -> tuple[str, str, int, str | None]:
    if key in _KEYS:
        return _KEYS[key]
    if len(key) == 1 and key.isalnum():
        code = f"Digit{key}" if key.isdigit() else f"Key{key.upper()}"
        return key, code, ord(key.upper()), key
    raise ValueError(f"no key definition for {key!r}")


class Chromium:
    """One headless browser; `with Chromium(dir) as b: page = b.open(url)`."""

    def __init__(self, user_data_dir: str | Path, binary: str | None = None, size: tuple[int, int] = (1000, 720)):
        binary = binary or find_chromium()
        if binary is None:
            raise ChromiumError("no chromium binary on PATH; `make chromium` installs Debian's")
        Path(user_data_dir).mkdir(parents=True, exist_ok=True)
        child_in, self._out = os.pipe()
        self._in, child_out = os.pipe()
        # Lift the child's ends to fds ≥ 10 first, so the dup2s onto 3 and 4 cannot clobber each other.
        lifted = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (child_in, child_out)]
        os.close(child_in)
        os.close(child_out)
        log = os.open(Path(user_data_dir) / "chromium.log", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        flags = ["--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe",
                 f"--user-data-dir={user_data_dir}", f"--window-size={size[0]},{size[1]}", "--no-first-run",
                 "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage", "--mute-audio",
                 # A background tab's timers and rAF are throttled; the measured page must not be.
                 "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                 "--disable-backgrounding-occluded-windows", "about:blank"]
        # The pipe protocol wants fds 3 and 4. posix_spawn's file actions put them there in the child
        # (dup2 clears close-on-exec) without running Python code between fork and exec.
        try:
            self.pid = os.posix_spawn(binary, [binary, *flags], os.environ, file_actions=[
                (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0), (os.POSIX_SPAWN_DUP2, log, 1),
                (os.POSIX_SPAWN_DUP2, log, 2), (os.POSIX_SPAWN_DUP2, lifted[0], 3),
                (os.POSIX_SPAWN_DUP2, lifted[1], 4)])
        finally:
            for fd in (*lifted, log):
                os.close(fd)
        self.returncode: int | None = None
        self.log_path = Path(user_data_dir) / "chromium.log"
        self._id = 0
        self._lock = threading.Lock()
        self._replies: dict[int, queue.Queue] = {}
        self.events: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True, name="chromium-pipe")
        self._reader.start()
        try:
            self.version = self.send("Browser.getVersion", timeout=60)["product"]
        except ChromiumError:
            self.close()
            tail = self.log_path.read_text(errors="replace").strip().splitlines()[-1:] or ["(no output)"]
            raise ChromiumError(f"{binary} did not answer on the DevTools pipe: {tail[0]}") from None

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._in, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                break
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                if "id" in msg and msg["id"] in self._replies:
                    self._replies[msg["id"]].put(msg)
                else:
                    self.events.put(msg)
        for q in list(self._replies.values()):
            q.put({"error": {"message": "chromium exited"}})

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30.0) -> dict:
        with self._lock:
            self._id += 1
            mid = self._id
            self._replies[mid] = q = queue.Queue()
            msg = {"id": mid, "method": method, "params": params or {}}
            if session:
                msg["sessionId"] = session
            os.write(self._out, json.dumps(msg).encode() + b"\0")
        try:
            reply = q.get(timeout=timeout)
        except queue.Empty:
            raise ChromiumError(f"{method}: no reply within {timeout:.0f} s") from None
        finally:
            self._replies.pop(mid, None)
        if "error" in reply:
            raise ChromiumError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def open(self, url: str) -> "Page":
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, session)
        page.send("Page.enable")
        # Headless tabs have no OS focus; emulate it so the page's blur handler does not fire.
        page.send("Emulation.setFocusEmulationEnabled", {"enabled": True})
        page.send("Page.navigate", {"url": url})
        return page

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def _wait(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def close(self) -> None:
        if self.poll() is None:
            try:
                self.send("Browser.close", timeout=5)
            except ChromiumError:
                pass
            if not self._wait(10):
                os.kill(self.pid, signal.SIGKILL)
                self._wait(10)
        for fd in (self._out, self._in):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "Chromium":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Page:
    def __init__(self, browser: Chromium, session: str):
        self.browser, self.session = browser, session

    def send(self, method: str, params: dict | None = None, timeout: float = 30.0) -> dict:
        return self.browser.send(method, params, self.session, timeout)

    def evaluate(self, expression: str):
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in r:
            raise ChromiumError(f"page script failed: {r['exceptionDetails'].get('text')} in {expression[:60]!r}")
        return r["result"].get("value")

    def state(self) -> dict:
        """The page's `window.playState` (see page.html), or {} before the page defined it."""
        return self.evaluate("window.playState ? JSON.parse(JSON.stringify(window.playState)) : {}") or {}

    def wait(self, predicate, timeout: float = 30.0, what: str = "condition", poll: float = 0.05) -> dict:
        """Poll the page state until `predicate(state)`; returns that state."""
        deadline = time.monotonic() + timeout
        while True:
            s = self.state()
            if s and predicate(s):
                return s
            if time.monotonic() > deadline:
                raise ChromiumError(f"timed out after {timeout:.0f} s waiting for {what}; page state: "
                                    f"{ {k: s.get(k) for k in ('connected', 'closed', 'distinct', 't', 'paused', 'errors', 'status')} }")
            time.sleep(poll)

    def key(self, key: str, down: bool = True, up: bool = True) -> None:
        """Press (and release) one key as a user would."""
        dom_key, code, vk, text = _key(key)
        base = {"key": dom_key, "code": code, "windowsVirtualKeyCode": vk, "nativeVirtualKeyCode": vk}
        if down:
            self.send("Input.dispatchKeyEvent", {**base, "type": "keyDown" if text else "rawKeyDown",
                                                 **({"text": text, "unmodifiedText": text} if text else {})})
        if up:
            self.send("Input.dispatchKeyEvent", {**base, "type": "keyUp"})

    def screenshot(self, path: str | Path) -> Path:
        data = self.send("Page.captureScreenshot", {"format": "png"})["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path
