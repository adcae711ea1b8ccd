"""Figures (paper Figs. 3–12) and the HTML/Markdown report."""

from gatetrace.report.report import build_report, write_report, write_trace_report

__all__ = ["build_report", "write_report", "write_trace_report"]
