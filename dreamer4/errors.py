"""How errors reach a user: one line each (the CLI and the GPU check print them so)."""


def one_line(e: BaseException) -> str:
    """An error's message on one line (YAML and torch messages span several)."""
    return " ".join(line.strip() for line in str(e).splitlines() if line.strip()) or type(e).__name__


class ConfigError(ValueError):
    """A config key or value is wrong; the message names it and what was expected."""
