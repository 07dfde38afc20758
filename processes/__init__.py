"""teledemo processes: each module has a main() and runs as python -m teledemo.processes.<name>."""
