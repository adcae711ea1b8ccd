"""Figures (paper Figs. 3–12) and the HTML/Markdown report."""

from gatetrace.report.report import build_report, write_report

__all__ = ["build_report", "write_report"]
