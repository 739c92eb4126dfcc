"""What a run leaves behind: its folder and metrics (rundir), the recording and trace (recorder), safe file
writing (files), provenance, and the comparison of runs."""
