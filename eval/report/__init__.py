"""Reporting: results files, markdown blocks, confidence intervals, timing, plots."""
