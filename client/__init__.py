"""Clients of the recede agent server (the gRPC client arrives with the server)."""
