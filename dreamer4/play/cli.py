"""`dreamer4 play`: serve the play page, replay a recorded log, or measure the page's FPS in Chromium.

    dreamer4 play                                   # the golden small model at http://127.0.0.1:8765/
    dreamer4 play --model BUNDLE | --tokenizer RUN --dynamics RUN
    dreamer4 play --replay runs/play/LOG.jsonl      # re-generate a recording, print its frames' hashes
    dreamer4 play --measure 20 [--screenshot P.png] # headless Chromium: distinct steps/s in the page

Errors in flags, the model or a log are one line on stderr, exit status 2 (docs/play.md).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

from dreamer4.config import PROFILES


def add_parser(sub) -> None:
    p = sub.add_parser("play", help="play inside the world model in the browser (docs/play.md)",
                       description=__doc__.splitlines()[0])
    m = p.add_argument_group("model (default: the golden model of --profile)")
    m.add_argument("--model", default="golden", metavar="golden|BUNDLE",
                   help="`golden` (checkpoints/<profile>/) or a bundle folder (default: %(default)s)")
    m.add_argument("--profile", default="small", choices=PROFILES, help="profile of the golden model")
    m.add_argument("--tokenizer", default=None, metavar="RUN", help="tokenizer run folder (with --dynamics)")
    m.add_argument("--dynamics", default=None, metavar="RUN", help="dynamics run folder (with --tokenizer)")
    m.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    s = p.add_argument_group("server")
    s.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default: loopback only; any other is reachable by others: a warning)")
    s.add_argument("--port", type=int, default=8765, help="TCP port, 0 = any free one (default: %(default)s)")
    s.add_argument("--record-dir", default="runs/play", help="where recordings go (default: %(default)s)")
    g = p.add_argument_group("game")
    g.add_argument("--k", type=int, default=4, help="sampling steps per frame (default: %(default)s)")
    g.add_argument("--fps", type=int, default=20, help="target frame rate (default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="first world seed; Enter goes to the next (default: 0)")
    g.add_argument("--domain", default="overworld", choices=("overworld", "nether"))
    g.add_argument("--prefix", type=int, default=32,
                   help="contractor steps played before the start context is taken (default: %(default)s)")
    g.add_argument("--noise-seed", type=int, default=0, help="generation noise seed (default: 0)")
    g.add_argument("--no-real", action="store_true", help="hide the real game beside the model's")
    g.add_argument("--no-compile", action="store_true",
                   help="stream without torch.compile (default: the sampler's choice, compiled at batch 1; "
                        "the first step then compiles, a one-off)")
    # One thread: on a 2-core machine the browser and the server need the other core, and two torch
    # threads stall in OpenMP barriers whenever a core is taken (docs/play.md "Speed").
    g.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: 1; --replay: the log's)")
    x = p.add_argument_group("other modes")
    x.add_argument("--replay", default=None, metavar="LOG", help="replay a recording's log and print frame hashes")
    x.add_argument("--measure", type=float, default=None, metavar="SECONDS",
                   help="serve on a free loopback port, load the page in headless Chromium, print its FPS")
    x.add_argument("--screenshot", default=None, metavar="PNG", help="with --measure: save a screenshot")
    p.set_defaults(func=run)


def _fail(text: str) -> None:
    print(f"dreamer4: play: {text}", file=sys.stderr)
    raise SystemExit(2)


def load_model(args):
    """The world model the flags name; `PlayError` with how to get one when there is none."""
    from dreamer4.play.session import PlayError
    from dreamer4.world_model import from_runs, golden_dir, load_world_model

    if (args.tokenizer is None) != (args.dynamics is None):
        raise PlayError("--tokenizer RUN and --dynamics RUN go together")
    if args.tokenizer is not None:
        return from_runs(args.tokenizer, args.dynamics, device=args.device)
    if args.model == "golden" and not golden_dir(args.profile).is_dir():
        raise PlayError(f"no world model to play: the golden {args.profile} model ({golden_dir(args.profile)}) "
                        f"is made by `make golden-model`; or pass --model BUNDLE or --tokenizer RUN --dynamics RUN")
    return load_world_model(args.model, args.profile, device=args.device)


def machine() -> str:
    import torch

    cpu = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads, fp32"


def run(args) -> None:
    import torch

    from dreamer4.play.session import PlayError

    try:
        if args.replay is not None:
            return _replay(args)
        torch.set_num_threads(args.threads or 1)
        model = load_model(args)
        if args.measure is not None:
            return _measure(args, model)
        return _serve(args, model)
    except PlayError as e:
        _fail(str(e))


def _server(args, model, **over):
    from dreamer4.play.server import PlayServer

    kw = dict(host=args.host, port=args.port, record_dir=args.record_dir, k=args.k, fps=args.fps, seed=args.seed,
              domain=args.domain, prefix=args.prefix, noise_seed=args.noise_seed, real=not args.no_real,
              compile=False if args.no_compile else None)
    return PlayServer(model, **{**kw, **over})


def _serve(args, model) -> None:
    from dreamer4.play.server import is_loopback

    server = _server(args, model)
    url = server.listen()
    if not is_loopback(args.host):
        print(f"dreamer4 play: warning: bound to {args.host}: anyone who can reach this address can play "
              f"(the socket still accepts only this page's own origin)", file=sys.stderr)
    print(f"dreamer4 play: {model.name}\n  open {url}  (Ctrl-C stops; recordings go to {args.record_dir}/)",
          file=sys.stderr, flush=True)
    server.serve_forever()


def _replay(args) -> None:
    import torch

    from dreamer4.envs.crafter import ACTION_NAMES
    from dreamer4.play.record import read_log
    from dreamer4.play.session import PlayError, PlaySession, model_identity, replay

    header, events = read_log(args.replay)
    torch.set_num_threads(args.threads or int(header.get("threads") or 1))
    model = load_model(args)
    logged, ours = header.get("model", {}), model_identity(model)
    for part in ("tokenizer", "dynamics"):
        a, b = logged.get(part) or {}, ours.get(part) or {}
        diff = [k for k in ("config_hash", "steps", "sha256") if a.get(k) is not None and a.get(k) != b.get(k)]
        if diff:
            raise PlayError(f"{args.replay} was recorded with {logged.get('name')!r}; this model is {model.name!r} "
                            f"({part} {', '.join(diff)} differ): pass the same --model or --tokenizer/--dynamics")
    # The log's compile choice too: compiled and eager passes agree only up to float rounding.
    compile = False if args.no_compile else header.get("compile")
    session = PlaySession(model, k=int(events[0]["k"]), noise_seed=int(header.get("noise_seed", 0)),
                          prefix=int(header.get("prefix", 32)), compile=compile)
    steps = differ = 0
    for ev, frame in replay(session, events):
        if ev["event"] == "reset":
            print(f"reset seed {frame.seed} {frame.domain} k {frame.k}")
        elif ev["event"] == "k":
            print(f"k {ev['k']}")
        else:
            steps += 1
            same = frame.hash == ev.get("hash")
            differ += not same
            print(f"{frame.start} {frame.t} {ACTION_NAMES[frame.action]} {frame.hash}" + ("" if same else
                  f"  DIFFERS from the log's {ev.get('hash')}"))
    print(f"replay: {steps} steps, " + ("every hash equals the log's" if not differ else
          f"{differ} differ from the log (same machine, torch build and --threads are needed for bit-equality)"),
          file=sys.stderr)
    if differ:
        raise SystemExit(1)


def measure_page(server, seconds: float, screenshot: str | None = None, warmup: float = 3.0,
                 profile_dir: str | None = None) -> dict:
    """Serve on a background thread, load the page in headless Chromium, count the distinct generated
    steps the page received over `seconds` (after `warmup`). Returns the numbers."""
    from dreamer4.play.chromium import Chromium

    url = server.start_background()
    try:
        with tempfile.TemporaryDirectory(prefix="dreamer4-chromium-") as tmp:
            with Chromium(profile_dir or tmp) as browser:
                page = browser.open(url)
                page.wait(lambda s: s.get("distinct", 0) >= 2, timeout=900, what="the first generated frames (a compile may come first)")
                time.sleep(warmup)
                a, t0 = page.state(), time.monotonic()
                time.sleep(seconds)
                b, t1 = page.state(), time.monotonic()
                if screenshot:
                    page.screenshot(screenshot)
    finally:
        server.stop()
    fps = (b["distinct"] - a["distinct"]) / (t1 - t0)
    return {"page_fps": fps, "seconds": t1 - t0, "steps": b["distinct"] - a["distinct"],
            "server_steps": server.stats["steps"], "k": b.get("k"), "target_fps": b.get("fps")}


def _measure(args, model) -> None:
    server = _server(args, model, host="127.0.0.1", port=0)
    r = measure_page(server, args.measure, args.screenshot)
    print(f"page FPS {r['page_fps']:.1f} (distinct generated steps/s counted in headless Chromium over "
          f"{r['seconds']:.1f} s; K {r['k']}, target {r['target_fps']}); model {model.name}; {machine()}")
    if args.screenshot:
        print(f"screenshot → {args.screenshot}", file=sys.stderr)
