"""Who is in control of the robot when a policy and an operator share a rig: the mapper's
arbiter, free of the bus."""
