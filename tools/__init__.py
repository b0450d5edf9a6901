"""Operator tools: thin command-line layers over companion/, sitl/ and mavlink_bridge/."""
