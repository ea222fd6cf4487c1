"""The robot's physics: wheel drives, base ground truth, arm joints, IMU, radiation field."""
