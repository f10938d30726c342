"""Rotary delta kinematics: IK / FK / Jacobian / workspace. Units mm and degrees."""
