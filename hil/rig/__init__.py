"""The rig's core: a scenario, the parts built from it, and the event loop that runs them.

scenario (keys, validation) -> wiring (the parts) -> master (the loop: I/O board, channel, firmware, FMU), with
the disturbance sources, the verdicts of ``[expect]`` and the signal handling that keeps files complete.
"""
