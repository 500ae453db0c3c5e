"""`dreamer4 play`: play inside the world model in the browser, in real time (docs/play.md).

- `keymap`   Crafter's keymap and the coalescing key state read once per step.
- `protocol` validation of client messages, packing of frame messages.
- `session`  the deterministic frame machine (start contexts, sampler, real game, event log, replay).
- `record`   mp4/GIF + JSONL action log; reading logs back.
- `server`   tornado page + WebSocket, the generator thread, the policies (one player, origin, limits).
- `chromium` headless Chromium over the DevTools pipe (browser test, `--measure`).
- `cli`      the command.
"""
