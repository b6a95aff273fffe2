"""Temporary: the old path of teleop.net.session, for teleop/runner.py and teleop/bench/zenoh.py until they import
teleop.net.session (both are being split in issue 16). Delete then; nothing else imports this."""

from teleop.net.session import Endpoints, ZenohNode, open_session, state_prefix  # noqa: F401
