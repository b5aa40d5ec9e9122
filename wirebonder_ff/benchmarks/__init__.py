"""
Benchmarks of the performance targets, run on demand.

``python -m wirebonder_ff.benchmarks SUBCOMMAND ...`` (also the ``benchmarks``
executable). Every subcommand prints human-readable progress lines and, as the
very last line of stdout, one JSON object with its figures:

``noilc --samples N [--repeats R] [--sweep]``
    NOILC updates of N samples with the solver the learner builds for the default
    configuration (nominal ``SP_hat``, gains, ``ilc.*``, the task's settle as end
    window), on random but smooth signals: ``samples``, ``setup_seconds``,
    ``first_update_seconds``, ``seconds`` (median of the repeats after the first),
    ``peak_rss_mb``, the bytes the update allocates per sample
    (``update_alloc_bytes_per_sample``, from tracemalloc) and, for N <= 4000,
    ``max_rel_error_vs_lifted`` against the dense lifted solution.
``fit --samples N [--grid P] [--sweep]``
    The control-relevant Wiener fit (:func:`~wirebonder_ff.core.wiener.fit_wiener`)
    on synthetic data (the training task repeated to N samples, the true Wiener
    feedforward plus filtered noise): ``samples``, ``seconds``, ``cost`` and
    ``grid_cost_ratio``, the fit's cost over the best cost of a dense
    (phi, theta2) grid at the fit's theta1 (a global P x P grid over the fit's
    search range, then a zoom around its best point); <= 1 means no grid point
    beats the fit.
``loop --mode lockstep --seconds S [--bringup] [--monitoring on|off|both]``
    ``raw_round_trip_hz`` of a plain rclpy ping-pong between two processes (the
    servo topics' message type and QoS, single-threaded executors), ``loop_hz`` of
    the real node set (three processes from the install tree, trials of the default
    task, samples over the controller's ``wall_seconds``), their ``ratio``. Bursts
    of the ping-pong alternate with the node set's trials in rounds of about 2 s,
    so both are measured under the same machine load; with ``--bringup`` also the
    one-process ``bringup`` (``bringup_loop_hz``), with ``--monitoring both`` also
    ``monitoring.publish`` false (``loop_hz_monitoring_off``).
``loop --mode realtime --rate HZ --seconds S [--trials]``
    The node set in realtime mode at HZ (the controller regulating, or running
    trials back to back): ``samples``, ``deadline_miss_fraction`` (the plant's
    missed samples: late or overrun, each sample once), ``period_jitter_us_p50/p99/
    max`` and ``latency_us_p99`` from the plant's ``diagnostics`` (differences of
    two snapshots, so start-up is excluded), and the round-trip times of the raw
    ping-pong with the realtime QoS for comparison.

``--sweep`` (noilc, fit) runs N = 1e4, 1e5, 1e6, each in a fresh process, and
reports how the time per sample grows. Every result carries
``other_processes_cpu_cores``, the CPU the rest of the machine used meanwhile
(the figures are only comparable on a quiet machine). Every process that talks
DDS runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` on a domain id of its
own (:mod:`wirebonder_ff.ros_domains`, the lock files the tests use too, so runs
never see each other), and every process a benchmark starts is ended again by
its process group (:class:`wirebonder_ff.processes.ProcessGroup`), also on errors
and on SIGTERM. Benchmarks are never timed assertions of the test suite.

One module per benchmark: :mod:`.noilc`, :mod:`.fit`, :mod:`.pingpong` (the raw
rclpy floor, also the hidden ``_pingpong`` subcommand of its child processes),
:mod:`.lockstep`, :mod:`.realtime`; :mod:`.sweep` for ``--sweep``, :mod:`.common`
for output, machine load, memory and the ROS phase of a measurement, :mod:`.cli`
for the command line. The dense NOILC oracle is :mod:`wirebonder_ff.oracles`.
"""

from .cli import main
from .fit import bench_fit, fit_data
from .lockstep import bench_lockstep
from .noilc import bench_noilc, smooth_signal
from .realtime import bench_realtime

__all__ = ['smooth_signal', 'bench_noilc', 'fit_data', 'bench_fit', 'bench_lockstep',
           'bench_realtime', 'main']
