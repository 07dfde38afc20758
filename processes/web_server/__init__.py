"""The web process's parts (not a process): TLS and pairing, what pages send, the server."""
