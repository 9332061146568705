"""The serial link to the exoskeleton's microcontroller, shared by the ``serial`` plant and the emulator.

- :mod:`kneeclinic.link.framing`: COBS framing with a CRC-32, and the streaming parser;
- :mod:`kneeclinic.link.messages`: the message types and their byte layout;
- :mod:`kneeclinic.link.emulator`: the microcontroller emulated on a pseudo-terminal;
- :mod:`kneeclinic.link.c_device`: the same with the C firmware core (``firmware/``) as its
  device half, through :mod:`kneeclinic.link.c_core` (ctypes), built on first use by
  :mod:`kneeclinic.link.firmware_build`;
- :mod:`kneeclinic.link.usb_latency`: a USB serial adapter's latency timer, checked and
  lowered when the port opens (and shown by ``kneeclinic ports``).

The protocol is documented for firmware writers in ``docs/serial-protocol.md``.
"""
