"""The errors teleop raises. Every one names the problem in its message."""


class TeleopError(Exception):
    """Base of every error teleop raises on purpose."""


class RobotModelError(TeleopError, ValueError):
    """A URDF that cannot be loaded, an unknown frame, an unsupported joint."""


class InputError(TeleopError, ValueError):
    """Bad input from a caller: wrong shape, NaN, a non-unit quaternion, an unknown name."""


class SingularJacobianError(TeleopError, ArithmeticError):
    """A closed-form pseudo-inverse was asked of a matrix it does not fit (shape or conditioning)."""


class ConfigError(TeleopError, ValueError):
    """A configuration file or flag with an unknown key or a bad value (CLI exit code 2)."""


class ReplayError(TeleopError):
    """A log that cannot be replayed (not an MCAP, not teleop's layout, no ticks, bad overrides)."""
