"""Edge-side transports of edgecomp: the wire protocols and the buses they run on.

The daemon (``edgecomp run``, in ``runtime``) uses these modules; they know
nothing about robots, models or the safety envelope. They import only numpy,
python-can, cantools, pymodbus and the standard library, and never
``runtime`` (dependencies point one way: ``runtime`` -> ``drivers``).

Modules
-------
messages
    Value objects handed to the application, all in SI units (rad, m, s):
    :class:`~drivers.messages.JointTarget`, :class:`~drivers.messages.CartesianTarget`,
    :class:`~drivers.messages.JointCommand`, status pages; and the wire codes
    :class:`~drivers.messages.DropReason`, :class:`~drivers.messages.FaultCode`,
    :class:`~drivers.messages.State`.
can_protocol
    The CAN protocol of ``deploy/edgecomp.dbc`` (docs/can-protocol.md): pure
    encode/decode of every frame (degrees and mm on the wire, converted here),
    AUTOSAR E2E Profile 1 CRC and rolling counter, a sender-side
    :class:`~drivers.can_protocol.FrameEncoder` and a receiver-side
    :class:`~drivers.can_protocol.FrameAssembler` that turns frames into
    complete validated messages or counted drop reasons. Never raises on bad
    input bytes.
can_bus
    :class:`~drivers.can_bus.CanBus`: a python-can bus from a config table
    (socketcan, pcan, slcan, virtual, ...), a bounded receive queue fed by a
    ``can.Notifier``, detection of a dead Notifier, bus-off and send errors,
    reconnect with exponential back-off, counters.
modbus_server
    :class:`~drivers.modbus_server.ModbusTargetServer`: a pymodbus Modbus TCP
    server (docs/modbus-map.md) with a writable target block taken atomically
    on a commit register change, and a read-only output block the application
    fills with :meth:`~drivers.modbus_server.ModbusTargetServer.publish`.
errors
    :class:`~drivers.errors.DriverConfigError` (a ``ValueError``),
    :class:`~drivers.errors.EncodeError` (a ``ValueError``),
    :class:`~drivers.errors.TransportError` (a ``ConnectionError``).

Typical use in the daemon::

    bus = CanBus(CanBusConfig.from_mapping(cfg["can"])); bus.open()
    asm = FrameAssembler(dof=6)                 # takes targets
    enc = FrameEncoder()                        # sends commands and status
    while running:
        msg = bus.recv(timeout_s=0.001)
        asm.poll(now)                           # expire stale sets
        result = asm.feed_message(msg) if msg else None
        if isinstance(result, (JointTarget, CartesianTarget)):
            ...                                 # pipeline -> q_cmd_rad
            bus.send_frames(enc.joint_command(q_cmd_rad))
"""
