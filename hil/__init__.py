"""The HIL rig: scenarios, co-simulation master, plant-side I/O board, recording and the CLI."""
