"""Pure models of the robot: kinematics, motor/joint dynamics, firmware emulation, bus timing, FMU adapter."""
