"""Figures and summaries of gateway logs (`apugw report`) and of evaluations (`apugw evaluate`).

    from gateway.report import build_report
    from gateway.report.figures import plot_parameter, plot_posteriors, plot_nis, plot_start, plot_roc
"""

from gateway.report.build import build_report

__all__ = ["build_report"]
