"""`deltacell estop`: emergency stop now (accepted without the control lock); latched until reset."""
from controller.commands._operator import simple_command

register = simple_command("estop", "/api/estop", "emergency stop: quick-stop every axis now (latched until reset)")
