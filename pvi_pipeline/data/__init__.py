"""LeRobot datasets (read v2.1/v3.0, write v3.0), video codec, frame windows, statistics."""
