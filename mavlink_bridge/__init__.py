"""All MAVLink I/O of formation: connections, autopilot adapters, peer exchange, signing, tlogs."""
