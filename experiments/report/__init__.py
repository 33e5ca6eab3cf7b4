"""The report of a ``qftjax run``: ``report.json`` (fields read by tools) and a self-contained
``report.html`` (plots embedded as data URIs, no network fetch, readable offline)."""
from experiments.report.build import PAPER, build_report
from experiments.report.html import write_html

__all__ = ["PAPER", "build_report", "write_html"]
