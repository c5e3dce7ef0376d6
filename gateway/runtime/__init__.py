"""The imperative shell around the pipeline: live buses, recorded files, signals, clocks."""
