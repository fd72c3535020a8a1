"""Subsystem worker process: answers setup and solve queries over Zenoh (see worker.py)."""
