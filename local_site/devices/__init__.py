"""Simulated hardware for the local site (stand-ins for the operator's physical devices)."""
