"""The daisyd daemon: it drives the robot's control loop and serves it over HTTP and WebSocket.

The loop and the backend run in the control core's process (:mod:`daisyd.core`, ``[daemon] control_process``,
the default), the daemon beside it at normal priority; with ``control_process = false`` the loop is a thread
of the daemon's own process (:mod:`.loop`), which is one process to debug or profile.

Layout (data flows one way: backend -> loop -> jobs -> API):

* :mod:`.config`: :class:`DaemonConfig`, loaded from a TOML file and command-line overrides.
* :mod:`.loop`: :class:`LoopRunner`, a dedicated thread (in the core's process, or in the daemon's own) ticking :class:`daisyd.control.ControlLoop` at a fixed
  rate with :class:`daisyd.clock.Pacer`; enable / disable / e-stop; loop health.
* :mod:`.jobs`: what the loop plays: primitive cycles, training runs, coarse-model fits, goals. Each job is a loop
  scheduler (quick, on the loop's thread) plus a worker thread for its heavy part (SAC updates, fits, disk).
* :mod:`.db`: SQLite persistence of runs, events and goals beside the artifact directory.
* :mod:`.telemetry`: WebSocket fan-out with a bounded queue per client.
* :mod:`.auth`: the bearer token (generated on first start, mode 0600).
* :mod:`.camera`: the camera view, rendered in its own process with its own PyBullet client.
* :mod:`.notify`: systemd ``sd_notify`` (READY, STATUS, a watchdog fed only while the loop is healthy).
* :mod:`.app`: builds the FastAPI app; :mod:`.routers`: thin routes per topic; :mod:`.schemas`: wire types.

Data directory (``--data-dir``)::

    DATA_DIR/token          bearer token (0600)
    DATA_DIR/daisyd.sqlite  runs, events, goals
    DATA_DIR/library/       the primitive library (versioned; copied from the shipped default on first start)
    DATA_DIR/runs/ID/       one folder per training run (transitions, checkpoints)
"""
