"""Figures and the HTML report (plotting only; the numbers come from the analysis)."""
