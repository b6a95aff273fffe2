"""Temporary: the old path of teleop.net.sender, for teleop/bench/zenoh.py until it imports teleop.net.sender
(it is being split in issue 16). Delete then; nothing else imports this."""

from teleop.net.sender import make_sender  # noqa: F401
