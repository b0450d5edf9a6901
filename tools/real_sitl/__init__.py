"""Start real PX4 / ArduCopter SITL instances for the real-stack benchmark (README.md)."""
