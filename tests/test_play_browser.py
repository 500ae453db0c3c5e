"""The play page in a real headless Chromium (Debian's `chromium`, driven over the DevTools pipe):
frames arrive, pause / single step / restart / reset work from the keyboard, a move key changes the
frame differently from noop under the same generation noise, and a screenshot is saved."""

import time

import pytest

from dreamer4.play.chromium import Chromium, find_chromium
from dreamer4.play.record import read_log
from dreamer4.play.server import PlayServer
from dreamer4.play.session import PlaySession, replay
from dreamer4.play.testing import tiny_starts, tiny_world_model

pytestmark = pytest.mark.slow

CHROMIUM = find_chromium()


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed and this run could not install it: "
                                             "`make chromium` (apt-get install chromium) before the tests")
def test_play_page_in_headless_chromium(tmp_path):
    model, starts = tiny_world_model(), tiny_starts()
    server = PlayServer(model, port=0, record_dir=tmp_path / "rec", k=2, fps=30, prefix=starts.prefix,
                        starts=starts, compile=False, log=lambda text: None)
    url = server.start_background()
    try:
        with Chromium(tmp_path / "profile", CHROMIUM) as browser:
            page = browser.open(url)
            s = page.wait(lambda s: s.get("distinct", 0) >= 5, 60, "generated frames to arrive")
            assert s["hello"]["model"].startswith("tiny-random") and s["drawn"] > 0

            page.key(".")  # pause: the step counter stops
            page.wait(lambda s: s["paused"], 10, "pause")
            time.sleep(0.3)  # a step already under way when the pause arrived may still land
            t = page.state()["t"]
            time.sleep(0.5)
            assert page.state()["t"] == t, "frames kept coming while paused"
            page.key("e")  # single step
            page.wait(lambda s: s["t"] == t + 1, 10, "one step")
            time.sleep(0.3)
            assert page.state()["t"] == t + 1

            def step_from_start(key=None) -> dict:
                page.key("Backspace")  # restart: same start context, same noise seed
                page.wait(lambda s: s["t"] == 0, 20, "restart")
                if key:
                    page.key(key)
                page.key("e")
                return page.wait(lambda s: s["t"] == 1, 10, "the first step after restart")

            noop, move, noop_again = step_from_start(), step_from_start("a"), step_from_start()
            assert noop["action"] == "noop" and move["action"] == "move_left"
            assert noop["hash"] == noop_again["hash"], "same start, noise and action gave another frame"
            assert move["hash"] != noop["hash"], "a move key did not change the frame"

            page.evaluate("document.getElementById('record').click()")  # record two steps
            page.wait(lambda s: s["recording"], 10, "recording to start")
            for key in ("d", " "):  # move right, do
                page.key(key)
                page.key("e")
            page.wait(lambda s: s["t"] == 3, 10, "two recorded steps")
            page.evaluate("document.getElementById('record').click()")
            recorded = page.wait(lambda s: s["recorded"], 10, "the recording's files")["recorded"][0]

            page.evaluate("(() => { const k = document.getElementById('k'); k.value = '4';"
                          " k.dispatchEvent(new Event('change')); })()")  # the K selector
            page.wait(lambda s: s["k"] == 4, 10, "K = 4")
            page.key("e")
            assert page.wait(lambda s: s["t"] == 4, 10, "a step at K = 4")["header"]["k"] == 4

            seed = page.state()["seed"]
            page.key("Enter")  # reset: a new start context (next world seed)
            s = page.wait(lambda s: s["seed"] == seed + 1 and s["t"] == 0, 60, "a new start context")
            page.key(".")  # resume
            page.wait(lambda s: not s["paused"] and s["t"] >= 5, 20, "frames after resuming")
            shot = page.screenshot(tmp_path / "play.png")
            assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 5000
            assert not page.state()["errors"], page.state()["errors"]
    finally:
        server.stop()
    assert server.stats["errors"] == 0

    # The recording replays to the page's hashes (what `dreamer4 play --replay` checks).
    header, events = read_log(tmp_path / "rec" / recorded["log"])
    fresh = PlaySession(model, k=2, prefix=starts.prefix, starts=starts, compile=False)
    steps = [(ev, f) for ev, f in replay(fresh, events) if ev["event"] == "step"]
    assert [f.hash for _, f in steps] == [ev["hash"] for ev, _ in steps] and len(steps) == 3
    assert steps[0][0]["hash"] == noop["hash"] and [ev["action"] for ev, _ in steps][1:] == [2, 5]
