"""What runs at 15 Hz: the robot (drivers or the world), the control task and its controllers."""
