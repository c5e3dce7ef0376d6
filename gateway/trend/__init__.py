"""Trend monitoring and prognostics: per-cycle trend records, in-run fault forecasts, a trend store per
APU serial number, and cycles-to-limit forecasts across runs.

    from gateway.trend.monitor import TrendMonitor     # pipeline observer -> /apu/trend, /apu/forecast
    from gateway.trend.store import TrendStore         # SQLite, one file, WAL, cycles in cycle-key order
    from gateway.trend import forecast                 # WLS trend fit, cycles-to-limit, alpha-lambda, PH
    from gateway.trend import calibration              # a type's fuel schedule and corrections from healthy logs
    from gateway.trend import correction, cycles, view # ambient corrections, cycle keys, `trend show` as data
"""
