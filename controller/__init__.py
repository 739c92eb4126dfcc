"""Controller design (LQR, T-S fuzzy PDC, ref [11]), observers, control laws and the embedded-style firmware."""
