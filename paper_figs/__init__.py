"""Paper figures and tables from result files only (`results/<experiment>/<profile>/`); docs/figures.md.

One script per figure, each `python -m paper_figs.<name> --profile P [--results DIR] [--out DIR]`
(PNG + PDF into `<out>/<profile>/`); `make figures` builds them all. Each module exposes
`load(results, profile, ...)` → data (raises `common.MissingResults` naming the command that makes
the missing input) and `plot(data)` → a matplotlib figure, which the notebooks
(`make_notebooks.py`, `make notebooks`) call too. Shared style: `style.py`.
"""
