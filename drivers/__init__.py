"""Hardware seen through small interfaces (drivers.interfaces) and their real implementations."""
