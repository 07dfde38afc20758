"""Command-line tools: the teledemo command, supervisor, inspect."""
