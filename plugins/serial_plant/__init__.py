"""The ``serial`` plant: the real exoskeleton (or its emulator) over a serial link.

Registered from :mod:`.plugin`; the protocol is in ``docs/serial-protocol.md``.
"""
