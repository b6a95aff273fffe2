"""Benchmarks. Each returns a plain, JSON-serialisable dict; a format_* function turns it into a table.

- ``bench_ik`` (bench/ik.py): offline IK, solve()'s defaults (dls on the kernel and the numpy path,
  DEFAULT_RESTARTS restarts) or every step method that fits J's shape, beside placo and TRAC-IK, on the same
  seeded poses, the same starts and the same tolerances, each result judged with the same measure.
- ``bench_tick`` (bench/tick.py): the controller's per-tick time (q and target in, command out) for every
  method beside placo's per-tick QP step, on the same moving target with the same limits, interleaved tick by
  tick in one run, with the tracking error beside the time (speed is not bought with accuracy).
- ``bench_loop`` (bench/loop.py): the real live loop (``teleop.runner.run``, scripted figure-8) and the loop
  alone (an empty tick), as FixedRateLoop measured them: missed deadlines, wake lateness, compute time; with
  ``record=True`` the live loop records (both sinks, a temporary run folder) and the result adds the
  records written, dropped and lost.
- ``bench_record`` (bench/record.py): the recording path: ``Recorder.put`` per call (time, net allocation)
  with the writer running both sinks, and the sinks' offline throughput (ticks/s, bytes per tick) on smooth
  rows (bench/rows.py: ``record_rows``).
- ``bench_replay`` (bench/replay.py): `teleop replay` of a recorded run (given, or a live `teleop run`
  recorded first), each replay a fresh process, with and without writing (--out) and beside the numpy MCAP
  encoder and the Python chain, interleaved: reading, replay and process times, x real time against issue
  7's 100x, identity.
- ``bench_filters`` (bench/filters.py): what the input filters buy (joint jerk) and what they cost (lag), per
  scenario; ``bench_serve`` (bench/serve.py): the live loop's lateness with the served web viewer attached
  (bench/browser.py: the headless chromium that opens the page), and without it; ``bench_zenoh``
  (bench/zenoh.py): sender -> applied latency over zenoh on localhost, and the loop's lateness with zenoh on.
  bench/common.py holds what they share.

Progress goes to stderr; stdout is left to the caller (the CLI prints the table or the JSON). The tick, loop and
replay results are declared reports (BenchTick, BenchLoop, BenchReplay; teleop.report): read like dicts, their
to_json() is the JSON. The names are
imported on first use (teleop._exports), so importing the package imports no benchmark.
"""

from teleop._exports import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "teleop.bench.ik": ("bench_ik", "format_ik_table"),
    "teleop.bench.tick": ("bench_tick", "format_tick_table", "tick_references", "TICK_DT", "BenchTick"),
    "teleop.bench.loop": ("bench_loop", "format_loop_table", "BenchLoop"),
    "teleop.bench.record": ("bench_record", "format_record_table", "RECORD_PUTS", "RECORD_ROWS", "RECORD_PACED_PUTS",
                            "RECORD_BATCHES"),
    "teleop.bench.rows": ("record_rows",),
    "teleop.bench.replay": ("bench_replay", "format_replay_table", "BenchReplay"),
    "teleop.bench.filters": ("bench_filters", "format_filters_table"),
    "teleop.bench.serve": ("bench_serve", "format_serve_table"),
    "teleop.bench.zenoh": ("bench_zenoh", "format_zenoh_table"),
})
