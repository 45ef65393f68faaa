"""The policy: what a LeRobot user installs (`--policy.type=fbwm`)."""
