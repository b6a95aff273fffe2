"""teleop: real-time teleoperation of a simulated arm with numerical IK on Pinocchio Jacobians."""

__version__ = "0.1.0"
