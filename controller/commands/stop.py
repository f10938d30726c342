"""`deltacell stop`: finish the current step, then IDLE (no control lock needed)."""
from controller.commands._operator import simple_command

register = simple_command("stop", "/api/stop", "stop after the current step (the daemon's cell goes IDLE)")
