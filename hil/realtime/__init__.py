"""Real time: the loop's OS settings (rt), the plant and controller nodes alone on a bus, the CAN log writer
process."""
