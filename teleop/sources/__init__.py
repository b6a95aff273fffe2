"""Target sources: every one has ``poll() -> Target | None`` (newest wins, never blocks) and ``close()``.

The public names (``__all__``) are imported on first use (PEP 562): a UDP run does not import zenoh.
"""

from teleop._exports import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "teleop.target": ("Target", "Source"),
    "teleop.sources.scripted": ("ScriptedSource", "make_trajectory"),
    "teleop.sources.udp": ("UdpSource",),
    "teleop.sources.zenoh": ("ZenohSource",),
    "teleop.sources.replay": ("ReplaySource",),
})
