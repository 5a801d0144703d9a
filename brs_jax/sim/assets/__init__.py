"""Package data of the simulator: the R1 kinematics JSON (``r1_kinematics.json``)."""
