"""The local site: where the operator is."""
