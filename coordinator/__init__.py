"""The coordinator: drives the negotiation with subsystem workers over Zenoh (see backend.py)."""
