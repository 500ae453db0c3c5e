"""docs/departures.md: every place the suite departs from the paper, generated from data.

The data is `docs/departures.yaml` (format in its header): per departure an id, what it is, what
the paper says (with its section / equation label), what we do and why, the config switch(es) and,
optionally, the result files holding a measured A/B. This module only reads that file and the
typed config; it imports no experiment runner.

- `render(data)` → the Markdown page: a table id | departure | paper | ours | switch (default at the
  small profile) | evidence. Defaults are read from `load_config("small")`, never stored in the YAML,
  so a changed default shows up as a stale page.
- `check(data)` → problems, one line each: missing or unknown fields, duplicate or malformed ids,
  switch keys that are not leaf fields of `dreamer4.config.Config`, evidence files that do not exist
  (or lie outside results/ and docs/).
- `python -m dreamer4.report.departures [--check]` (`make departures` / `make departures-check`):
  write the page, or exit 1 when it differs from the rendering or `check` finds problems.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from pathlib import Path
from typing import Any

import yaml

from dreamer4.config import REPO_ROOT, Config
from dreamer4.config_load import load_config
from dreamer4.io import atomic_write_text

DATA = Path("docs/departures.yaml")
PAGE = Path("docs/departures.md")
PROFILE = "small"  # the profile whose defaults the table shows

REQUIRED = ("id", "what", "paper", "ours", "switch")
OPTIONAL = ("evidence",)
EVIDENCE_KEYS = ("file", "note")
EVIDENCE_ROOTS = ("results", "docs")
_ID = re.compile(r"^[a-z][a-z0-9_]*$")
_MISSING = object()


def load(path: Path | str = REPO_ROOT / DATA) -> dict:
    return yaml.safe_load(Path(path).read_text()) or {}


def entries(data: Any) -> list:
    """The departure list of `data` (the parsed YAML), or [] when it has none."""
    items = data.get("departures") if isinstance(data, dict) else None
    return items if isinstance(items, list) else []


def switches(entry: dict) -> list[str]:
    """`switch` as a list of keys: null → [], a string → [it]."""
    value = entry.get("switch")
    if value is None:
        return []
    return [value] if isinstance(value, str) else list(value)


def lookup(cfg: Any, key: str) -> Any:
    """The value of dotted leaf `key` in the config `cfg`; `_MISSING` unless it names a field that is
    not itself a section."""
    node = cfg
    for part in key.split("."):
        if not dataclasses.is_dataclass(node) or part not in {f.name for f in dataclasses.fields(node)}:
            return _MISSING
        node = getattr(node, part)
    return _MISSING if dataclasses.is_dataclass(node) else node


# --------------------------------------------------------------------------- check


def check(data: Any, root: Path | str = REPO_ROOT, cfg: Config | None = None) -> list[str]:
    """Problems with the departures data, one line each (empty = fine). Evidence paths are relative
    to `root`; switch keys are checked against `cfg` (default: a `Config()`: the field tree is the
    same at every profile)."""
    root, cfg = Path(root), cfg or Config()
    if not isinstance(data, dict) or not isinstance(data.get("departures"), list):
        return ["the data must be a mapping with a list under 'departures'"]
    extra = sorted(set(data) - {"departures"})
    problems = [f"unknown top-level key(s) {extra}; only 'departures'"] if extra else []
    seen: set[str] = set()
    for i, entry in enumerate(data["departures"]):
        if not isinstance(entry, dict):
            problems.append(f"departure #{i + 1}: expected a mapping, got {entry!r}")
            continue
        name = entry.get("id") if isinstance(entry.get("id"), str) else f"#{i + 1}"
        problems += [f"{name}: {p}" for p in _check_entry(entry, seen, root, cfg)]
    return problems


def _check_entry(entry: dict, seen: set[str], root: Path, cfg: Config) -> list[str]:
    out = [f"missing field '{k}'" for k in REQUIRED if k not in entry]
    unknown = sorted(set(entry) - set(REQUIRED) - set(OPTIONAL))
    if unknown:
        out.append(f"unknown field(s) {unknown}; valid: {', '.join(REQUIRED + OPTIONAL)}")
    ident = entry.get("id")
    if "id" in entry and (not isinstance(ident, str) or not _ID.match(ident)):
        out.append(f"id {ident!r} must be a lower-case identifier")
    elif isinstance(ident, str):
        if ident in seen:
            out.append(f"duplicate id {ident!r}")
        seen.add(ident)
    for key in ("what", "paper", "ours"):
        if key in entry and (not isinstance(entry[key], str) or not entry[key].strip()):
            out.append(f"'{key}' must be non-empty text")
    switch = entry.get("switch")
    if not (switch is None or isinstance(switch, str)
            or (isinstance(switch, list) and switch and all(isinstance(k, str) for k in switch))):
        out.append(f"'switch' must be null, a dotted key or a non-empty list of them, got {switch!r}")
    else:
        out += [f"switch {k!r} is not a config field of dreamer4/config.py"
                for k in switches(entry) if lookup(cfg, k) is _MISSING]
    evidence = entry.get("evidence", [])
    if not isinstance(evidence, list):
        return out + [f"'evidence' must be a list of {{file, note}}, got {evidence!r}"]
    for j, item in enumerate(evidence):
        if not isinstance(item, dict) or set(item) != set(EVIDENCE_KEYS) \
                or not all(isinstance(item[k], str) and item[k].strip() for k in EVIDENCE_KEYS):
            out.append(f"evidence #{j + 1} must be exactly {{file, note}} with non-empty text, got {item!r}")
            continue
        path = Path(item["file"])
        if path.is_absolute() or ".." in path.parts or path.parts[0] not in EVIDENCE_ROOTS:
            out.append(f"evidence file {item['file']!r} must be a relative path under results/ or docs/")
        elif not (root / path).is_file():
            out.append(f"evidence file {item['file']!r} does not exist")
    return out


# --------------------------------------------------------------------------- render


def _cell(text: Any) -> str:
    """One Markdown table cell: a single line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _value(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        value = list(value)
    return yaml.safe_dump(value, default_flow_style=True, allow_unicode=True).strip().removesuffix("...").strip()


def _switch_cell(entry: dict, cfg: Config) -> str:
    keys = switches(entry)
    if not keys:
        return "—"
    parts = []
    for key in keys:
        value = lookup(cfg, key)
        parts.append(f"`{key}` = `{_value(value)}`" if value is not _MISSING else f"`{key}` (unknown)")
    return "<br>".join(parts)


def _evidence_cell(entry: dict) -> str:
    items = [e for e in entry.get("evidence") or [] if isinstance(e, dict)]
    if not items:
        return "—"
    # Links are relative to the page (docs/): results/x → ../results/x, docs/x → x.
    links = []
    for e in items:
        target = Path(str(e.get("file", "")))
        href = Path(*target.parts[1:]) if target.parts[:1] == ("docs",) else Path("..") / target
        links.append(f"{_cell(e.get('note', ''))} ([{target.as_posix()}]({href.as_posix()}))")
    return "<br>".join(links)


def render(data: Any, cfg: Config | None = None) -> str:
    """The Markdown page for `data` (the parsed YAML); defaults from `cfg` (default: the small profile)."""
    cfg = cfg or load_config(PROFILE)
    items = [e for e in entries(data) if isinstance(e, dict)]
    lines = [
        "# Departures from the paper",
        "",
        f"Generated from `{DATA.as_posix()}` by `make departures` (`dreamer4/report/departures.py`); "
        f"`make departures-check` fails when this page is stale. Edit the YAML, not this page.",
        "",
        f"Every place the suite departs from the paper (`../shared/paper/dreamer4.tex`), or fills in "
        f"what the paper leaves unstated: {len(items)} entries. *switch*: the dotted config key(s) of "
        f"`dreamer4/config.py` that turn it on/off or set it, with the default at the `{PROFILE}` "
        f"profile (`load_config(\"{PROFILE}\")`); — where no config field does. *evidence*: measured "
        f"A/Bs with the numbers as the linked file states them.",
        "",
        f"| id | departure | paper | ours | switch (default at {PROFILE}) | evidence |",
        "|---|---|---|---|---|---|",
    ]
    for e in items:
        cells = [f"`{e.get('id')}`", _cell(e.get("what", "")), _cell(e.get("paper", "")),
                 _cell(e.get("ours", "")), _switch_cell(e, cfg), _evidence_cell(e)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dreamer4.report.departures", description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true",
                        help=f"exit 1 when {PAGE} differs from the rendering or the data has problems")
    args = parser.parse_args(argv)
    data = load(REPO_ROOT / DATA)
    problems = check(data)
    page = REPO_ROOT / PAGE
    if args.check:
        current = page.read_text() if page.is_file() else None
        if current != render(data):
            problems.append(f"{PAGE} is stale: run `make departures`")
        for p in problems:
            print(p)
        return 1 if problems else 0
    if problems:
        for p in problems:
            print(p)
        return 1
    atomic_write_text(page, render(data))
    print(f"wrote {PAGE} ({len(entries(data))} departures)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
