"""SITL emulator: inner-loop-stabilized vehicles (linear outer-loop model) behind an emulated
PX4 or ArduPilot MAVLink interface."""
