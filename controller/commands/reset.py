"""`deltacell reset`: clear a FAULT or ESTOP latch (back to DISABLED; power on again to move)."""
from controller.commands._operator import simple_command

register = simple_command("reset", "/api/reset", "clear the FAULT/ESTOP latch (the cell goes DISABLED)",
                          needs_lock=True)
