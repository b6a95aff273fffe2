"""The network side: the zenoh session plumbing every zenoh user shares, and the operator's and the supervisor's
programs that talk to a run.

    session    zenoh:KEY addresses, endpoints, open_session, ZenohNode (the run's session); used low down by the
               config's checks, the zenoh source and the state sink
    sender     `teleop stream`: UdpSender, ZenohSender, stream_trajectory, stream_scenario
    keyboard   `teleop stream --keyboard`: run_keyboard (on the sender)
    watch      `teleop watch`: the monitor of the state runs publish (teleop.net.watch.watch: the module bears
               the function's name, so it is not exported here)

Two layers in one folder (pyproject.toml [tool.importlinter], docs/ARCHITECTURE.md): session sits below the
config, the programs above the runner (the sender plays scripted streams through it).

The public names (``__all__``) are imported on first use (PEP 562): importing teleop.net imports no zenoh.
"""

from teleop._exports import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "teleop.net.session": ("Endpoints", "ZenohNode", "open_session", "parse_zenoh_url", "check_key"),
    "teleop.net.sender": ("UdpSender", "ZenohSender", "make_sender", "StreamStats", "stream_trajectory",
                          "stream_scenario"),
    "teleop.net.keyboard": ("KeyState", "run_keyboard"),
    "teleop.net.watch": ("format_watch",),
})
