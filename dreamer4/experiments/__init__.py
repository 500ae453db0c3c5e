"""Experiments: declarative specs (`spec`) and their runners (`cascade`); results go to
`results/<experiment>/<profile>/` as self-describing JSON (DESIGN §9)."""
