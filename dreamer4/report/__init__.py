"""Reports generated from result files only: tables (`tables`), claim verdicts (`claims`) and
the paper's own numbers (`paper`) for the side-by-side columns."""
