"""Shared pieces: keys, message codecs, Zenoh sessions, the service runner, MCAP I/O, metrics, rig profiles."""
