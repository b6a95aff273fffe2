"""The network side: the zenoh session plumbing every zenoh user shares, and the operator's and the supervisor's
programs that talk to a run.

    session    zenoh:KEY addresses, endpoints, open_session, ZenohNode (the run's session); used low down by the
               config's checks, the zenoh source and the state sink
    sender     `teleop stream`: UdpSender, ZenohSender, stream_trajectory, stream_scenario
    keyboard   `teleop stream --keyboard`: run_keyboard (on the sender)
    watch      `teleop watch`: the monitor of the state runs publish

Two layers in one folder (pyproject.toml [tool.importlinter], docs/ARCHITECTURE.md): session sits below the
config, the apps above the runner (the sender plays scripted trajectories through it).
"""
