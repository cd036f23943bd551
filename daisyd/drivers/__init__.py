"""The hardware path: CAN motor protocol and array, Vive tracker, safety layer, hardware backend, and an
emulated Daisy on the bus.

Layers, each in its module (data flows down to up):

* :mod:`~daisyd.drivers.protocol`: pure MIT-mode ``encode_*`` / ``decode_*`` frame functions and the
  :class:`~daisyd.drivers.protocol.MotorProtocol` interface (a new protocol is one subclass);
* :mod:`~daisyd.drivers.config`: the ``[hardware]`` TOML table (joint -> bus, id, model; buses; motor
  ranges and back-drive friction; tracker; limits; watchdog; stop); examples in ``daisyd/drivers/configs/``;
* :mod:`~daisyd.drivers.motors`: :class:`~daisyd.drivers.motors.MotorArray`, one batched exchange per tick
  over any python-can interface, reply deadlines, missed-reply faults, bus-off, enable sequencing;
* :mod:`~daisyd.drivers.tracker`: the Vive tracker (OpenVR) and a UDP pose stream;
* :mod:`~daisyd.drivers.safety`: watchdog, e-stop latch, limit checks, the event hub (the stop sequence
  itself is :class:`daisyd.safety.StopSequence`, shared with the simulator);
* :mod:`~daisyd.drivers.actuated`: :class:`~daisyd.drivers.actuated.ActuatedBackend`, what the CAN and HEBI
  backends share (state, e-stop latch, trips, the stop's keeper thread, the host's watchdog hold, close);
* :mod:`~daisyd.drivers.hardware`: :class:`~daisyd.drivers.hardware.HardwareBackend` and
  :func:`~daisyd.drivers.hardware.make_hardware_backend`;
* :mod:`~daisyd.drivers.emulator`: the emulated Daisy (PyBullet behind the protocol) with fault injection.
* :mod:`~daisyd.drivers.hebi`: :class:`~daisyd.drivers.hebi.HebiBackend`, the paper's Daisy on HEBI X-series
  modules through hebi-py (``daisyd serve --backend hebi``), and :mod:`~daisyd.drivers.hebi_emulator`, the
  PyBullet Daisy behind hebi-py's ``Group`` interface.

On the robot: bring the SocketCAN interfaces up (``ip link set can0 up type can bitrate 1000000``),
calibrate ``sign`` / ``offset_rad`` in a copy of ``configs/daisy.toml``, then
``daisyd serve --backend hardware --config daisy.toml``.

Without a robot: ``daisyd serve --backend hardware --config daisyd/drivers/configs/emulated.toml`` (the
emulator starts in the same process on ``virtual`` buses); ``daisyd emulate --drive`` walks the
reference gait over the protocol and prints figures; ``daisyd emulate --config
configs/emulated-multicast.toml`` serves the emulator to another process (inside a network namespace
with a multicast route on lo; give each bus a ``port`` of its own). ``daisyd bench can`` (the emulator in
another process) and ``daisyd bench loop`` measure the exchange rate and the loop's period error
(``benchmarks/can/README.md``).

Stops: an e-stop, a trip, ``disable()`` and ``close()`` hold every joint, stand the robot down and only then
take the motors out of motor mode (out of it these backdrivable motors give no torque: the robot
would fall); ``[hardware.stop]`` sets how (see :mod:`~daisyd.drivers.hardware`).

The daemon's hook: ``backend.events`` is an :class:`~daisyd.drivers.safety.EventHub`
(``subscribe(callback)`` or ``drain()``); faulted joints and ``"estop"`` appear in
``RobotState.faults``; ``backend.estop()`` / ``backend.reset_estop()`` drive the latch.
"""
