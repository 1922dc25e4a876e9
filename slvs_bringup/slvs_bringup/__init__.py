"""SLVS bringup: start scripts, project command, path optimizer, recording, reports."""
