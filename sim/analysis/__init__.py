"""What is made of a run: its record (records.py: the one record type of both paths, and
loading a run back), metrics, the report, plots, the replay, the MCAP export, and the live
view of a running fleet (status.py)."""
