"""Crafter's keymap (`crafter.run_gui`) and the coalescing key state the play server reads once per step.

Keys are the browser's `KeyboardEvent.key`, normalized by the page: single characters lowercased,
" " → "space", "Tab" → "tab" (so caps lock or shift do not change the action, as in pygame).

Which action a step takes (Crafter's own rule in `run_gui`, kept so play feels the same):
  1. the latest key *pressed* since the previous step, even if already released (a tap between two
     frames is never lost);
  2. else the first key *held*, in keymap order;
  3. else noop.
Any number of key events between two steps collapse into that one decision: a flood of key events
changes state, never the generation rate.
"""

from __future__ import annotations

import threading

from dreamer4.envs.crafter import ACTION_NAMES

# Key → Crafter action name, in `crafter.run_gui`'s order (the order decides among held keys).
KEYMAP: dict[str, str] = {
    "a": "move_left",
    "d": "move_right",
    "w": "move_up",
    "s": "move_down",
    "space": "do",
    "tab": "sleep",
    "r": "place_stone",
    "t": "place_table",
    "f": "place_furnace",
    "p": "place_plant",
    "1": "make_wood_pickaxe",
    "2": "make_stone_pickaxe",
    "3": "make_iron_pickaxe",
    "4": "make_wood_sword",
    "5": "make_stone_sword",
    "6": "make_iron_sword",
}
NOOP = ACTION_NAMES.index("noop")
ACTION_OF_KEY: dict[str, int] = {key: ACTION_NAMES.index(name) for key, name in KEYMAP.items()}

# Keys the page handles itself (sent as control messages, not key events).
CONTROL_KEYS: dict[str, str] = {
    "enter": "reset: a new start context (next world seed)",
    "backspace": "restart this start context (same world, same noise)",
    ".": "pause / resume",
    "e": "one step while paused",
}


class KeyState:
    """Held keys + the latest key pressed since the last step; thread-safe (the socket's event loop
    writes, the generator thread reads)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._held: set[str] = set()
        self._pressed: str | None = None

    def press(self, key: str) -> None:
        with self._lock:
            self._held.add(key)
            self._pressed = key

    def release(self, key: str | None = None) -> None:
        """Release `key`, or every key (the page lost focus: no key may stay stuck down)."""
        with self._lock:
            if key is None:
                self._held.clear()
            else:
                self._held.discard(key)

    def clear(self) -> None:
        with self._lock:
            self._held.clear()
            self._pressed = None

    def take_action(self) -> int:
        """The action of the next step (module docstring); forgets the pressed key."""
        with self._lock:
            key, self._pressed = self._pressed, None
            if key is None:
                key = next((k for k in KEYMAP if k in self._held), None)
        return NOOP if key is None else ACTION_OF_KEY[key]
