"""Real hardware: Elmo SimplIQ drives over RS-232, a fake drive for tests, the actuator backend.

- :mod:`server.hardware.elmo` -- the ASCII-interpreter driver (:class:`ElmoDrive`), typed
  errors, unit conversion (:class:`AxisScale`).
- :mod:`server.hardware.fake_elmo` -- :class:`FakeElmoDrive`, the same protocol on a real
  pyserial port (a pty) with no hardware, with switches for every fault path.
- :mod:`server.hardware.backend` -- :class:`ElmoActuators`, three axes (pulley x, pulley y,
  linear stage) implementing :class:`rads_core.hardware.Actuators`.
"""
