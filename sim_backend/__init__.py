"""Simulated backend implementing the drivers interfaces: rendered camera, CiA 402 drive emulator on a virtual CAN bus, chuck emulator on a pty, world model."""
