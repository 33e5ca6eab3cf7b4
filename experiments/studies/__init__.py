"""One-off what-if studies behind statements in the closing notes and the docs (each runnable
with ``python -m experiments.studies.<name>``, writing JSON to stdout)."""
