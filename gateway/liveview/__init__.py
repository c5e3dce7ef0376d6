"""Live view in Foxglove: the gateway's channels served over Foxglove's WebSocket protocol.

    options   `--foxglove [HOST:]PORT`, `--foxglove-tls CERT KEY`, `--speed X`; open_live_view(args, db)
    server    LiveViewServer: foxglove-sdk's server, read-only (no capability), and what it can count
    sink      FoxgloveSink: a pipeline sink the shell tees beside the MCAP log
    channels  the extra live channels (decoded ECU signals, fault events, foxglove.Log): schemas, records

foxglove-sdk is optional (`pip install 'apu-gateway[foxglove]'`): nothing here imports it until a
command is given --foxglove.
"""
