"""Recording: the shared-memory ring and writer process (teleop.record.recorder), the row layout
(teleop.schema, teleop.record.rows), the sinks (MCAP, Rerun, zenoh state, raw), and the log format both ways:
teleop.record.mcap_format (the constants and records), mcap_reader, log (``load_log``, also ``teleop.load_log``);
the run folder as a ROS 2 bag (bag_metadata: metadata.yaml and the channels' QoS) and a cut log finalized
(mcap_repair).

The public names (``__all__``) are imported on first use (PEP 562): the writer process imports only the sinks
it runs (the Rerun SDK is slow to import).
"""

from teleop._exports import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "teleop.record.recorder": ("Recorder",),
    "teleop.schema": ("row_dtype",),
    "teleop.record.rows": ("RowFiller",),
    "teleop.record.mcap_sink": ("McapSink",),
    "teleop.record.rerun_sink": ("RerunSink",),
    "teleop.record.zenoh_sink": ("ZenohStateSink",),
    "teleop.record.raw_sink": ("RawSink", "read_raw"),
    "teleop.record.bag_metadata": ("write_bag_metadata", "write_from_mcap"),
    "teleop.record.mcap_repair": ("repair",),
})
