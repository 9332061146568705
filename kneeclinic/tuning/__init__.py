"""Identification and tuning of the data-collection PID on a new device (relay feedback).

- :mod:`.relay`: the test's controller (a deadband probe, then a relay with hysteresis);
- :mod:`.analysis`: the test's trace into an estimate, with the consistency checks;
- :mod:`.rule`: the estimate into PID gains (the rule, its margins and clamps);
- :mod:`.store`: tuned gains kept per participant and device, and the gains a session uses;
- :mod:`.step`: the test run as a passive session through the session path and supervisor;
- :mod:`.process`: the same test in a control process of its own, for a UI at wall-clock pace or on a device.
"""
