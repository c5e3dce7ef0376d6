"""Frames <-> values: E2E protection, the fast decoder, and the gateway's frame encoder."""
