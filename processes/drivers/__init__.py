"""What the robot-driver processes share (not processes): the driver loop, the MuJoCo
scene loader, and the glue to LeRobot's robots and teleoperators."""
