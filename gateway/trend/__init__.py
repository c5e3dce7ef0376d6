"""Trend monitoring and prognostics: per-cycle trend records, in-run fault forecasts, a trend store per
APU serial number, and cycles-to-limit forecasts across runs.

    from gateway.trend.monitor import TrendMonitor     # pipeline observer -> /apu/trend, /apu/forecast
    from gateway.trend.store import TrendStore         # SQLite, one file, WAL
    from gateway.trend import forecast                 # WLS trend fit, cycles-to-limit, alpha-lambda, PH
"""
