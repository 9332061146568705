"""The serial link to the exoskeleton's microcontroller, shared by the ``serial`` plant and the emulator.

- :mod:`kneeclinic.link.framing`: COBS framing with a CRC-32, and the streaming parser;
- :mod:`kneeclinic.link.messages`: the message types and their byte layout;
- :mod:`kneeclinic.link.emulator`: the microcontroller emulated on a pseudo-terminal.

The protocol is documented for firmware writers in ``docs/serial-protocol.md``.
"""
