"""The remote site: the robot, its simulator and its cameras."""
